"""Shapes, gradients and the identity-at-init properties of the real masker architecture (small sizes)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from afp.masker.config import ConfigError, MaskerConfig, preset
from afp.masker.film import FiLMAdapter
from afp.masker.losses import masker_loss
from afp.masker.model import AFPMasker, count_parameters
from afp.masker.temporal import FeatureTemporal, QueryTemporal


def _model(**kw) -> AFPMasker:
    torch.manual_seed(0)
    return AFPMasker(preset("small", text_dim=24, **kw))


def _text(b: int) -> torch.Tensor:
    return F.normalize(torch.randn(b, 24), dim=-1)


@pytest.mark.parametrize("t", [1, 5])
def test_output_shapes(t: int):
    model = _model(num_frames=t).eval()
    frames = torch.rand(2, t, 3, 40, 56)  # not a multiple of 16: the FPN interpolates to exact sizes
    logits = model(frames, _text(2), torch.tensor([1.0, 0.0]))
    assert logits.shape == (2, t, 40, 56)
    masks = model.predict(frames, _text(2))
    assert masks.shape == (2, t, 40, 56) and masks.min() >= 0 and masks.max() <= 1
    assert torch.isfinite(logits).all()


def test_all_queries_and_single_image():
    model = _model(num_queries=3).eval()
    out = model(torch.rand(1, 2, 3, 32, 32), _text(1), all_queries=True)
    assert out.shape == (1, 2, 3, 32, 32)
    assert model(torch.rand(2, 3, 32, 32), _text(2)).shape == (2, 1, 32, 32)


def test_gradients_reach_every_trainable_module():
    """Every parameter gets a non-zero gradient. Zero-initialised layers (FiLM gamma/beta, deformable
    offsets/weights) block gradient to what feeds them at step 0, so take one optimiser step first."""
    model = _model(num_queries=2).train()
    frames, target = torch.rand(2, 5, 3, 32, 32), (torch.rand(2, 5, 32, 32) > 0.7).float()
    text, has = _text(2), torch.tensor([1.0, 0.0])
    opt = torch.optim.SGD(model.parameters(), lr=0.05)
    for _ in range(2):
        opt.zero_grad()
        loss, _ = masker_loss(model(frames, text, has), target)
        loss.backward()
        opt.step()
    opt.zero_grad()
    masker_loss(model(frames, text, has), target)[0].backward()
    dead = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert dead == []
    assert count_parameters(model, trainable_only=True) == count_parameters(model)


def test_film_is_identity_at_init_and_respects_ranges():
    film = FiLMAdapter(text_dim=24, channels=16)
    q = torch.randn(3, 2, 16)
    torch.testing.assert_close(film(q, _text(3), torch.ones(3)), q)
    with torch.no_grad():
        for layer in (film.gamma, film.beta):
            layer.weight.normal_(0, 5.0)
    text = _text(3)
    h = film.embed(text)
    gamma = torch.tanh(film.gamma(h))
    assert gamma.abs().max() <= 1
    out_text = film(q, text, torch.ones(3))
    out_none = film(q, text, torch.zeros(3))
    gate = torch.sigmoid(film.gate(h))
    torch.testing.assert_close(out_text - q, gate[:, None] * (gamma[:, None] * q + film.beta(h)[:, None]))
    torch.testing.assert_close(out_none - q, 0.2 * (out_text - q))  # no instruction: gate scaled by 0.2


def test_text_changes_the_mask_once_film_is_trained():
    model = _model().eval()
    frames = torch.rand(1, 2, 3, 32, 32)
    a, b = _text(1), _text(1)
    torch.testing.assert_close(model(frames, a), model(frames, b))  # identity FiLM: text has no effect yet
    with torch.no_grad():
        model.decoder.film[0].beta.weight.normal_(0, 1.0)
    assert not torch.allclose(model(frames, a), model(frames, b))


def test_feature_temporal_is_causal_and_resets_per_window():
    mod = FeatureTemporal(8)
    x = torch.randn(2 * 4, 8, 3, 3)  # two windows of T=4
    out = mod(x, 4)
    y = x.clone()
    y[3] += 1.0  # change the last frame of window 0
    out2 = mod(y, 4)
    torch.testing.assert_close(out[:3], out2[:3])  # earlier frames do not see the future
    torch.testing.assert_close(out[4:], out2[4:])  # the next window starts from h_0 = 0
    torch.testing.assert_close(out[:, :4], x[:, :4])  # the pass-through half is untouched


def test_query_temporal_summary_is_a_convex_combination():
    mod = QueryTemporal(6)
    q = torch.randn(3 * 5, 2, 6)
    s = mod(q, 5).view(3, 5, 2, 6)
    assert torch.allclose(s[:, 0], s[:, 4])  # one summary shared by every frame of the window
    qt = q.view(3, 5, 2, 6)
    assert (s[:, 0] <= qt.max(1).values + 1e-6).all() and (s[:, 0] >= qt.min(1).values - 1e-6).all()


def test_reference_preset_sizes():
    cfg = preset("reference", text_dim=384)
    assert (cfg.d_model, cfg.ffn_dim, cfg.n_heads, cfg.n_points, cfg.enc_layers, cfg.dec_layers, cfg.num_queries,
            cfg.num_frames) == (256, 1024, 8, 4, 1, 1, 1, 5)
    model = AFPMasker(cfg)
    assert model.backbone.channels == {"s2": 16, "s4": 24, "s8": 40, "s16": 960}
    assert 5e6 < count_parameters(model) < 1e7


def test_bad_configs_are_named():
    with pytest.raises(ValueError, match="divisible by n_heads"):
        MaskerConfig(d_model=60, n_heads=8)
    with pytest.raises(ConfigError, match="unknown masker preset"):
        preset("huge")
    model = _model()
    with pytest.raises(ValueError, match=r"frames must be \[B, T, 3, H, W\]"):
        model(torch.rand(1, 2, 1, 32, 32), _text(1))
    with pytest.raises(ValueError, match="text must be"):
        model(torch.rand(1, 2, 3, 32, 32), torch.rand(1, 7))


def test_imagenet_weights_are_used_only_from_the_local_cache(tmp_path, monkeypatch: pytest.MonkeyPatch):
    from pathlib import Path

    from torchvision.models import MobileNet_V3_Large_Weights, mobilenet_v3_large

    from afp.masker.backbone import MobileNetV3Pyramid

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    assert "not in the local torch hub cache" in MobileNetV3Pyramid(1.0, pretrained=True).weights_source
    torch.manual_seed(1)
    reference = mobilenet_v3_large(weights=None, dilated=True)
    cache = tmp_path / "torch_home" / "hub" / "checkpoints"
    cache.mkdir(parents=True)
    torch.save(reference.state_dict(), cache / Path(MobileNet_V3_Large_Weights.IMAGENET1K_V1.url).name)
    net = MobileNetV3Pyramid(1.0, pretrained=True)
    assert net.weights_source.startswith("ImageNet")
    torch.testing.assert_close(net.features[16][0].weight, reference.features[16][0].weight)
    assert "no ImageNet weights for width 0.5" in MobileNetV3Pyramid(0.5, pretrained=True).weights_source

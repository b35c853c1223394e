"""OpenVLA adapter (protocol v2) on the tiny build: afp's native OpenVLA classes at toy widths, random init."""

from __future__ import annotations

import pytest
import torch
from family_fixtures import one_thread, raw_batch, tiny_adapter_fixtures, toy_meta  # noqa: F401 - fixture

from afp.grounding import afp_loss, pool_mask_to_grid

pytestmark = pytest.mark.usefixtures("one_thread")


adapter, policy = tiny_adapter_fixtures("afp_adapters.openvla.adapter:OpenVLAAdapter")


@pytest.fixture(scope="module")
def batch(adapter, policy):
    raw = raw_batch(adapter, policy)
    return raw, adapter.preprocess(policy, raw)


def _masks(raw, cams):
    return {c: raw["observation.afp_mask." + c.split(".")[-1]] for c in cams}


def test_token_grid_two_cameras_256_tokens_each_after_bos(adapter, policy, batch):
    from afp_adapters.openvla.adapter import model_of

    grid = adapter.token_grid(policy)
    assert grid.cameras == ["observation.images.top", "observation.images.wrist"]
    assert [(v.offset, v.rows, v.cols) for v in grid.views] == [(1, 16, 16), (257, 16, 16)]
    assert grid.views[0].fit.resize == "stretch"
    # the grid is what the towers produce: 256 patches per fused backbone per camera
    patches = model_of(policy).image_embeddings(batch[1]["pixel_values"])
    assert patches.shape[1] == grid.n_tokens == 512


def test_prompt_labels_and_query_rows(adapter, policy, batch):
    from afp_adapters.openvla.adapter import model_of
    from afp_adapters.openvla.processor import PROMPT_TEMPLATE

    raw, b = batch
    proc = adapter.processor(policy)
    tok, acts = proc.tokenizer, proc.actions
    ids, labels, pos = b["input_ids"], b["labels"], b["action_positions"]
    assert tok.decode(ids[0, 1 : pos[0, 0]]) == PROMPT_TEMPLATE.format(instruction=raw["task"][0].lower())
    assert ids[0, 0] == tok.bos_token_id
    act_ids = ids.gather(1, pos)  # action tokens: the last 256 ids below vocab_size, then </s>; loss only there
    assert bool(((act_ids >= acts.vocab_size - 256) & (act_ids < acts.vocab_size)).all())
    assert acts.vocab_size == model_of(policy).vocab_size == len(tok)
    assert torch.equal(labels.gather(1, pos), act_ids)
    assert bool((ids.gather(1, pos[:, -1:] + 1) == tok.eos_token_id).all())
    assert int((labels != -100).sum()) == ids.shape[0] * (pos.shape[1] + 1)
    rows = adapter.query_rows(b, adapter.token_grid(policy).n_tokens)
    assert torch.equal(rows + 1, pos + 512)  # the rows right before each action token
    target = proc.normalise_actions(b["action_target"])
    assert (acts.decode(act_ids) - target).abs().max() <= 1.0 / 255 + 1e-6


def test_action_tokenizer_matches_openvla_binning():
    from afp_adapters.openvla.processor import ActionTokenizer

    t = ActionTokenizer(vocab_size=32000)
    a = torch.tensor([-1.0, -0.999, 0.0, 0.5, 0.999, 1.0, 3.0])
    ids = t.encode(a)
    assert ids.tolist()[0] == 32000 - 1 and ids.tolist()[-1] == 32000 - 256  # np.digitize semantics
    assert bool(((ids >= 31744) & (ids < 32000)).all())
    assert t.bins.numel() == 256 and t.bin_centers.numel() == 255
    assert (t.decode(ids)[:6] - a[:6]).abs().max() < 2 / 255 + 1e-6


def test_capture_equals_eager_attention_and_float64_reference(adapter, policy, batch):
    """SDPA host + probe vs the host's own eager attention weights (values and gradients) and the kit's
    float64 reference from the same q/k."""
    from afp_adapters.openvla.adapter import model_of

    raw, b = batch
    grid = adapter.token_grid(policy)
    w = pool_mask_to_grid(_masks(raw, adapter.camera_keys(policy)), grid)
    lora_b = [p for n, p in policy.named_parameters() if "lora_B" in n and "language_model" in n and "q_proj" in n]
    assert lora_b
    with adapter.attention_capture(policy, b, reference=True) as rec:
        loss, _ = adapter.policy_loss(policy, b)
    assert (rec.attention.double() - rec.reference_attention()).abs().max().item() < 1e-6
    g_probe = torch.autograd.grad(afp_loss(rec.attention, w).loss, lora_b)

    model = model_of(policy)
    cfg = model.language_model.config
    old = cfg._attn_implementation
    cfg._attn_implementation = "eager"
    try:
        mm = model.multimodal_inputs(b["input_ids"], b["attention_mask"], b["pixel_values"], b["labels"])
        ref_out = model.language_model(**mm, output_attentions=True, use_cache=False)
    finally:
        cfg._attn_implementation = old
    rows, cols = adapter.query_rows(b, grid.n_tokens), grid.key_indices()
    layers = []
    for li in adapter.trained_layers(policy):
        a = ref_out.attentions[li]
        sel = torch.stack([a[i][:, rows[i]] for i in range(a.shape[0])])
        layers.append(sel[..., cols].mean(dim=(1, 2)))
    ref = torch.stack(layers)
    diff = (ref - rec.layer_attention).abs().max().item()
    print(f"openvla probe vs eager: max abs diff {diff:.3g}")
    assert diff < 1e-5, diff
    g_ref = torch.autograd.grad(afp_loss(ref.mean(0), w).loss, lora_b)
    for x, y in zip(g_probe, g_ref):
        assert (x - y).abs().max().item() < 1e-5 * max(1.0, y.abs().max().item())
    assert sum(float(g.abs().sum()) for g in g_probe) > 0
    assert torch.allclose(loss, ref_out.loss, atol=1e-5)


def test_capture_leaves_no_hooks_even_after_an_error(adapter, policy, batch):
    from afp_adapters.openvla.adapter import model_of

    modules = list(model_of(policy).language_model.modules())

    def hooks():  # transformers installs some hooks of its own; count ours by difference
        return [(len(m._forward_hooks), len(m._forward_pre_hooks)) for m in modules]

    before = hooks()
    with pytest.raises(RuntimeError, match="boom"):
        with adapter.attention_capture(policy, batch[1]):
            assert hooks() != before
            raise RuntimeError("boom")
    assert hooks() == before
    assert adapter.trained_layers(policy) == [0, 1]


def test_gradient_checkpointing_records_each_layer_once(adapter):
    """With HF gradient checkpointing the backward recomputes every layer; only forward calls count."""
    from afp_adapters.openvla.adapter import model_of

    pol = adapter.build_policy(toy_meta(), {"tiny": True})
    b = adapter.preprocess(pol, raw_batch(adapter, pol))
    ref = adapter.forward(pol, b)
    lm = model_of(pol).language_model
    lm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    lm.train()
    try:
        out = adapter.forward(pol, b)
        assert out.layer_attention.shape[0] == 2
        (out.action_loss + out.attention.sum()).backward()
        assert torch.allclose(out.attention, ref.attention, atol=1e-6)
        assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for _, p in adapter.trainable_parameters(pol))
    finally:
        lm.gradient_checkpointing_disable()


def test_lora_follows_openvla_recipe_and_state_is_not_on_the_policy(adapter, policy):
    peft_cfg = policy.peft_config["default"]
    assert (peft_cfg.r, peft_cfg.lora_alpha, peft_cfg.lora_dropout) == (32, 16, 0.0)
    lora = {n.split(".lora_A")[0] for n, _ in policy.named_parameters() if ".lora_A." in n}
    assert not any("lm_head" in n for n in lora)  # all-linear leaves the output head out
    assert any(".vision_backbone.featurizer." in n for n in lora) and any(".projector.fc3" in n for n in lora)
    assert all(p.requires_grad == ("lora_" in n) for n, p in policy.named_parameters())
    assert not any(k.startswith("_afp") for k in vars(policy))  # state lives in the adapter's PolicyStates
    info = adapter.describe(policy)
    assert info.tiny is True and info.checkpoint_format == "openvla" and info.tokens_per_camera
    assert adapter.describe().tiny is None


def test_bad_input_names_what_is_missing(adapter, policy):
    from afp.kit import UserError

    raw = raw_batch(adapter, policy)
    raw.pop("observation.images.wrist")
    with pytest.raises(KeyError, match="observation.images.wrist"):
        adapter.preprocess(policy, raw)
    with pytest.raises(UserError, match="not dataset features"):
        adapter.build_policy(toy_meta(), {"tiny": True, "cameras": ["observation.images.side"]})
    with pytest.raises(UserError, match="unknown openvla option"):
        adapter.build_policy(toy_meta(), {"tiny": True, "lora_rank": 8})
    with pytest.raises(UserError, match=r"--pretrained.*policy\.tiny=true"):
        adapter.build_policy(toy_meta(), {})


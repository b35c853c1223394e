"""OpenVLA adapter on a tiny, structurally faithful OpenVLA (timm ViTs + transformers Llama, random init)."""

from __future__ import annotations

import json
import math

import pytest
import torch
from family_fixtures import evaluate, one_thread, raw_batch, toy_dataset, toy_meta  # noqa: F401 - fixture

from afp.grounding import afp_loss, pool_mask_to_grid

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def adapter():
    from afp_adapters.openvla.adapter import OpenVLAAdapter

    return OpenVLAAdapter()


@pytest.fixture(scope="module")
def policy(adapter):
    return adapter.build_policy(toy_meta(), {})


def _masks(raw, cams):
    return {c: raw["observation.afp_mask." + c.split(".")[-1]] for c in cams}


def test_token_grid_two_cameras_256_tokens_each_after_bos(adapter, policy):
    grid = adapter.token_grid(policy)
    assert grid.cameras == ["observation.images.top", "observation.images.wrist"]
    assert [(v.offset, v.rows, v.cols) for v in grid.views] == [(1, 16, 16), (257, 16, 16)]
    assert grid.views[0].fit.resize == "stretch"


def test_prompt_labels_and_query_rows(adapter, policy):
    from afp_adapters.openvla.adapter import PROMPT_TEMPLATE, unwrap

    raw = raw_batch(adapter, policy)
    batch = adapter.preprocess(policy, raw)
    tok = adapter._state(policy)["tokenizer"]
    acts = adapter._state(policy)["actions"]
    ids, labels, pos = batch["input_ids"], batch["labels"], batch["action_positions"]
    text = tok.decode(ids[0, 1 : pos[0, 0]])
    assert text == PROMPT_TEMPLATE.format(instruction=raw["task"][0].lower())
    assert ids[0, 0] == tok.bos_token_id
    # action tokens are the last 256 ids of the vocabulary, then </s>; loss only on those
    act_ids = ids.gather(1, pos)
    assert bool(((act_ids >= acts.vocab_size - 256) & (act_ids < acts.vocab_size)).all())
    assert acts.vocab_size == unwrap(policy).vocab_size == len(tok)
    assert torch.equal(labels.gather(1, pos), act_ids)
    eos_pos = pos[:, -1:] + 1
    assert bool((ids.gather(1, eos_pos) == tok.eos_token_id).all())
    assert int((labels != -100).sum()) == ids.shape[0] * (pos.shape[1] + 1)
    # query rows are the multimodal positions right before each action token
    rows = adapter.query_rows(batch, adapter.token_grid(policy).n_tokens)
    assert torch.equal(rows + 1, pos + 512)
    # decoded actions are the (normalised) targets up to half a bin
    settings = adapter._state(policy)["settings"]
    target = adapter._normalise_actions(settings, batch["action_target"])
    assert (acts.decode(act_ids) - target).abs().max() <= 1.0 / 255 + 1e-6


def test_action_tokenizer_matches_openvla_binning():
    from afp_adapters.openvla.adapter import ActionTokenizer

    t = ActionTokenizer(vocab_size=32000)
    a = torch.tensor([-1.0, -0.999, 0.0, 0.5, 0.999, 1.0, 3.0])
    ids = t.encode(a)
    assert ids.tolist()[0] == 32000 - 1 and ids.tolist()[-1] == 32000 - 256  # np.digitize semantics
    assert bool(((ids >= 31744) & (ids < 32000)).all())
    assert (t.decode(ids)[:6] - a[:6]).abs().max() < 2 / 255 + 1e-6


def test_single_camera_forward_equals_the_models_own_forward(adapter):
    """The adapter builds [BOS | patches | prompt] itself (for several cameras); with one camera it must
    give exactly the loss of the model's Prismatic forward."""
    from afp_adapters.openvla.adapter import unwrap

    pol = adapter.build_policy(toy_meta(), {"cameras": ["observation.images.top"]})
    raw = raw_batch(adapter, pol)
    batch = adapter.preprocess(pol, raw)
    out = adapter.forward(pol, batch, capture=False)
    model = unwrap(pol)
    ref = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                pixel_values=batch["pixel_values"][0], labels=batch["labels"])
    assert torch.allclose(out.action_loss, ref.loss, atol=1e-6)
    assert adapter.token_grid(pol).n_tokens == 256


def test_probe_capture_equals_eager_attention_with_gradients(adapter, policy):
    from afp_adapters.openvla.adapter import unwrap

    raw = raw_batch(adapter, policy)
    batch = adapter.preprocess(policy, raw)
    grid = adapter.token_grid(policy)
    w = pool_mask_to_grid(_masks(raw, adapter.camera_keys(policy)), grid)
    lora_b = [p for n, p in policy.named_parameters() if "lora_B" in n and "language_model" in n and "q_proj" in n]
    assert lora_b
    out = adapter.forward(policy, batch)  # SDPA host + probe
    g_probe = torch.autograd.grad(afp_loss(out.attention, w).loss, lora_b)

    model = unwrap(policy)
    cfg = model.language_model.config
    old = cfg._attn_implementation
    cfg._attn_implementation = "eager"
    try:
        mm = adapter._multimodal_inputs(model, batch)
        n = int(mm.pop("n_patches"))
        ref_out = model.language_model(**mm, output_attentions=True, use_cache=False)
    finally:
        cfg._attn_implementation = old
    rows, cols = adapter.query_rows(batch, n), grid.key_indices()
    layers = []
    for li in adapter.probed_layers(policy):
        a = ref_out.attentions[li]
        sel = torch.stack([a[b][:, rows[b]] for b in range(a.shape[0])])
        layers.append(sel[..., cols].mean(dim=(1, 2)))
    ref = torch.stack(layers)
    diff = (ref - out.layer_attention).abs().max().item()
    print(f"openvla probe vs eager: max abs diff {diff:.3g}")
    assert diff < 1e-5, diff
    g_ref = torch.autograd.grad(afp_loss(ref.mean(0), w).loss, lora_b)
    for a, b in zip(g_probe, g_ref):
        assert (a - b).abs().max().item() < 1e-5 * max(1.0, b.abs().max().item())
    assert sum(float(g.abs().sum()) for g in g_probe) > 0
    assert torch.allclose(out.action_loss, ref_out.loss, atol=1e-5)


def test_capture_leaves_no_hooks_even_after_an_error(adapter, policy):
    from afp_adapters.openvla.adapter import decoder_layers, unwrap

    raw = raw_batch(adapter, policy)
    batch = adapter.preprocess(policy, raw)
    modules = list(unwrap(policy).language_model.modules())

    def hooks():  # transformers installs some hooks of its own; count ours by difference
        return [(len(m._forward_hooks), len(m._forward_pre_hooks)) for m in modules]

    before = hooks()
    grid = adapter.token_grid(policy)
    rows = adapter.query_rows(batch, grid.n_tokens)
    with pytest.raises(RuntimeError, match="boom"):
        with adapter.capture(policy, rows, grid.key_indices(), batch["attention_mask"]):
            assert hooks() != before
            raise RuntimeError("boom")
    assert hooks() == before
    assert len(decoder_layers(unwrap(policy))) == 2
    assert adapter.probed_layers(policy) == [0, 1]


def test_gradient_checkpointing_records_each_layer_once(adapter):
    """With HF gradient checkpointing the backward recomputes every layer; only forward calls count."""
    from afp_adapters.openvla.adapter import unwrap

    pol = adapter.build_policy(toy_meta(), {})
    batch = adapter.preprocess(pol, raw_batch(adapter, pol))
    ref = adapter.forward(pol, batch)
    lm = unwrap(pol).language_model
    lm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    lm.train()
    try:
        out = adapter.forward(pol, batch)
        assert out.layer_attention.shape[0] == 2
        (out.action_loss + out.attention.sum()).backward()
        assert torch.allclose(out.attention, ref.attention, atol=1e-6)
        assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for _, p in adapter.trainable_parameters(pol))
    finally:
        lm.gradient_checkpointing_disable()


def test_bad_batch_names_what_is_missing(adapter, policy):
    raw = raw_batch(adapter, policy)
    raw.pop("observation.images.wrist")
    with pytest.raises(KeyError, match="observation.images.wrist"):
        adapter.preprocess(policy, raw)
    with pytest.raises(ValueError, match="not dataset features"):
        adapter.build_policy(toy_meta(), {"cameras": ["observation.images.side"]})


def test_finetune_cli_losses_fall_and_lora_reloads(adapter, tmp_path):
    from typer.testing import CliRunner

    from afp.cli.main import app
    from afp_adapters.openvla.adapter import load_openvla_model

    out = tmp_path / "run"
    args = ["finetune", "--adapter", "openvla", "--dataset", str(toy_dataset()), "--masks", "feature",
            "--output-dir", str(out), "--steps", "30", "--batch-size", "4", "--seed", "0", "--no-progress",
            "--set", "afp.lam=20000", "--set", "optim.lr=0.003", "--set", "optim.weight_decay=0",
            "--set", "log_every=5", "--set", "save_every=30"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    first, last = rows[0], rows[-1]
    assert last["action_loss"] < first["action_loss"]
    assert last["afp_loss"] < 0.7 * first["afp_loss"]
    pol_dir = out / "policy"
    act0, afp0 = evaluate(adapter, adapter.build_policy(toy_meta(), {}), seeds=(0,))  # the run's initialisation
    act1, afp1 = evaluate(adapter, adapter.load_policy(str(pol_dir), toy_meta()), seeds=(0,))
    print(f"openvla e2e: loss {act0:.4f} -> {act1:.4f}, afp {afp0:.4f} -> {afp1:.4f}")
    assert act1 < act0 and afp1 < 0.7 * afp0
    assert (pol_dir / "adapter_model.safetensors").is_file() and (pol_dir / "adapter_config.json").is_file()
    # the base (built here, not loaded) is saved as a remote-code checkpoint that loads without afp
    base = load_openvla_model(str(pol_dir / "base"))
    assert type(base).__module__.startswith("transformers_modules")
    # reload: the saved LoRA weights are the ones in the reloaded policy, and they change its outputs
    from peft.utils import get_peft_model_state_dict
    from safetensors.torch import load_file

    loaded = adapter.load_policy(str(pol_dir), toy_meta())
    saved = load_file(str(pol_dir / "adapter_model.safetensors"))
    assert saved and all("lora_" in k for k in saved)
    now = get_peft_model_state_dict(loaded)
    assert set(now) == set(saved)
    assert all(torch.equal(now[k], saved[k]) for k in saved)
    assert any(float(v.abs().max()) > 0 for k, v in saved.items() if "lora_B" in k)  # training moved LoRA B
    assert all(p.requires_grad == ("lora_" in n) for n, p in loaded.named_parameters())
    fresh = adapter.load_policy(str(pol_dir / "base"), toy_meta())  # base checkpoint + fresh (zero-B) LoRA
    raw = raw_batch(adapter, loaded)
    with torch.no_grad():
        a = adapter.forward(loaded, adapter.preprocess(loaded, raw))
        b = adapter.forward(fresh, adapter.preprocess(fresh, raw))
    assert math.isfinite(float(a.action_loss))
    assert not torch.allclose(a.attention, b.attention)


def test_adapter_is_listed():
    from afp.plugins import get_spec

    spec = get_spec("openvla")
    assert spec.status == "ok" and spec.extra == "openvla"

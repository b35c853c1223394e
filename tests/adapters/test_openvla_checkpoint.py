"""OpenVLA on a checkpoint folder in the ``openvla/openvla-7b`` layout, loaded with afp's own model code.

The fixture is written here from the published layout's facts, independently of afp's loader: ``config.json``
with OpenVLAConfig's fields, safetensors shards + ``model.safetensors.index.json`` under the checkpoint's key
names (``vision_backbone.featurizer.*`` / ``.fused_featurizer.*`` built by timm with LayerScale stored as
``scale_factor``, ``projector.fc1/fc2/fc3``, ``language_model.model.*``, ``language_model.lm_head.*``), tokenizer
files and ``preprocessor_config.json``; towers and Llama at tiny widths.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from family_fixtures import one_thread, raw_batch, toy_dataset, toy_meta  # noqa: F401 - fixture

pytestmark = pytest.mark.usefixtures("one_thread")

# afp's tiny tower ids (afp_adapters.openvla.modeling.TINY_TIMM_MODELS) and the architectures they stand for
TOWERS = [
    ("afp-tiny/vit_dinov2_reg4", "vit_large_patch14_reg4_dinov2", 32),
    ("afp-tiny/vit_siglip", "vit_so400m_patch14_siglip_224", 24),
]
LLM = {"model_type": "llama", "hidden_size": 64, "intermediate_size": 96, "num_hidden_layers": 2,
       "num_attention_heads": 4, "num_key_value_heads": 2, "max_position_embeddings": 512, "bos_token_id": 1,
       "eos_token_id": 2, "pad_token_id": 3, "tie_word_embeddings": False, "rms_norm_eps": 1e-6}


def write_openvla_layout(folder: Path, seed: int = 0, shards: int = 2) -> dict[str, torch.Tensor]:
    """Write the folder; return the tensors under their checkpoint names."""
    import timm
    from safetensors.torch import save_file
    from transformers import LlamaConfig, LlamaForCausalLM

    from afp.kit.tiny_text import make_tiny_tokenizer

    torch.manual_seed(seed)
    folder.mkdir(parents=True, exist_ok=True)
    tok = make_tiny_tokenizer()
    tok.save_pretrained(folder)
    text = {**LLM, "vocab_size": len(tok) + 64}
    config = {
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                     "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
        "arch_specifier": "no-align+fused-gelu-mlp", "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive", "image_sizes": [32, 32], "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048, "model_type": "openvla", "n_action_bins": 256,
        "norm_stats": {"bridge_orig": {"action": {"q01": [-0.03] * 7, "q99": [0.03] * 7,
                                                  "mask": [True] * 6 + [False]}}},
        "output_projector_states": False, "pad_to_multiple_of": 64, "pad_token_id": 3, "text_config": text,
        "timm_model_ids": [t[0] for t in TOWERS], "timm_override_act_layers": [None, None],
        "torch_dtype": "bfloat16", "transformers_version": "4.40.1", "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    (folder / "preprocessor_config.json").write_text(json.dumps({
        "image_processor_type": "PrismaticImageProcessor", "use_fused_vision_backbone": True,
        "image_resize_strategy": "resize-naive", "input_sizes": [[3, 32, 32], [3, 32, 32]],
        "interpolations": ["bicubic", "bicubic"], "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]],
        "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]]}))
    (folder / "modeling_prismatic.py").write_text("# the checkpoint's own remote code would be here\n")
    tensors: dict[str, torch.Tensor] = {}
    width = 0
    for prefix, (_, arch, dim) in zip(("featurizer", "fused_featurizer"), TOWERS):
        vit = timm.create_model(arch, pretrained=False, num_classes=0, img_size=32, embed_dim=dim, depth=3,
                                num_heads=2, patch_size=2, mlp_ratio=2.0)
        for k, v in vit.state_dict().items():
            k = k[: -len("gamma")] + "scale_factor" if k.endswith(".gamma") else k
            tensors[f"vision_backbone.{prefix}.{k}"] = v
        width += dim
    for name, (i, o) in {"fc1": (width, 4 * width), "fc2": (4 * width, 64), "fc3": (64, 64)}.items():
        lin = torch.nn.Linear(i, o)
        tensors[f"projector.{name}.weight"], tensors[f"projector.{name}.bias"] = lin.weight.data, lin.bias.data
    lm = LlamaForCausalLM(LlamaConfig(**{k: v for k, v in text.items() if k != "model_type"}))
    tensors.update({f"language_model.{k}": v for k, v in lm.state_dict().items()})
    tensors = {k: v.detach().clone().contiguous() for k, v in tensors.items()}
    names = sorted(tensors)
    weight_map = {}
    for s in range(shards):
        part = names[s::shards]
        fname = f"model-{s + 1:05d}-of-{shards:05d}.safetensors"
        save_file({k: tensors[k] for k in part}, str(folder / fname), metadata={"format": "pt"})
        weight_map.update({k: fname for k in part})
    (folder / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    return tensors


@pytest.fixture(scope="module")
def layout(tmp_path_factory):
    folder = tmp_path_factory.mktemp("openvla-7b-layout") / "ckpt"
    return folder, write_openvla_layout(folder)


def _names_shapes(folder: Path) -> dict[str, tuple[int, ...]]:
    from afp_adapters.openvla.checkpoint import weight_names

    return weight_names(folder)


def test_native_load_consumes_every_tensor_in_the_checkpoint_layout(layout):
    from afp_adapters.openvla.modeling import (
        OpenVLAForActionPrediction,
        to_checkpoint_name,
    )

    folder, tensors = layout
    model = OpenVLAForActionPrediction.from_pretrained(folder)
    state = {to_checkpoint_name(k): v for k, v in model.state_dict().items()}
    assert set(state) == set(tensors)
    assert all(torch.equal(state[k], tensors[k]) for k in tensors)
    assert model.vision_backbone.featurizer.blocks[0].ls1.gamma.data_ptr() != 0  # timm 1.x name in the module
    assert model.config.norm_stats["bridge_orig"]["action"]["q99"] == [0.03] * 7
    assert model.vocab_size == model.config.text_config.vocab_size - 64
    bf16 = OpenVLAForActionPrediction.from_pretrained(folder, dtype="bfloat16")
    assert {p.dtype for p in bf16.parameters()} == {torch.bfloat16}
    # the multimodal forward runs on the loaded weights: [BOS, 256 + 256 patches, prompt]
    px = torch.randn(1, 6, 32, 32)
    out = model(input_ids=torch.tensor([[1, 40, 41, 42]]), attention_mask=torch.ones(1, 4, dtype=torch.long),
                pixel_values=px)
    assert out.logits.shape[:2] == (1, 4 + 256) and torch.isfinite(out.logits).all()


def test_a_missing_or_unexpected_tensor_is_named(layout, tmp_path):
    from safetensors.torch import load_file, save_file

    from afp.kit import UserError
    from afp_adapters.openvla.modeling import OpenVLAForActionPrediction

    folder, _ = layout
    for case, victim in (("missing", "vision_backbone.fused_featurizer.blocks.1.attn.qkv.weight"),
                         ("unexpected", "vision_backbone.featurizer.blocks.9.ls1.scale_factor"),
                         ("misshaped", "projector.fc3.bias")):
        bad = tmp_path / case
        shutil.copytree(folder, bad)
        index = json.loads((bad / "model.safetensors.index.json").read_text())
        shard = bad / index["weight_map"].get(victim, "model-00001-of-00002.safetensors")
        sd = load_file(str(shard))
        if case == "missing":
            sd.pop(victim)
            index["weight_map"].pop(victim)
        elif case == "unexpected":
            sd[victim] = torch.ones(32)
            index["weight_map"][victim] = shard.name
        else:
            sd[victim] = torch.zeros(63)
        save_file(sd, str(shard))
        (bad / "model.safetensors.index.json").write_text(json.dumps(index))
        with pytest.raises(UserError, match=victim.replace(".", r"\.")):
            OpenVLAForActionPrediction.from_pretrained(bad)
    qwen = tmp_path / "qwen"
    shutil.copytree(folder, qwen)
    fields = json.loads((qwen / "config.json").read_text())
    fields["text_config"]["model_type"] = "qwen2"
    (qwen / "config.json").write_text(json.dumps(fields))
    with pytest.raises(UserError, match="Llama backbones only.*remote_code"):
        OpenVLAForActionPrediction.from_pretrained(qwen)


def test_finetune_cli_from_the_layout_saves_a_folder_that_predicts_actions(layout, tmp_path):
    from typer.testing import CliRunner

    from afp.cli.main import app
    from afp_adapters.openvla.adapter import OpenVLAAdapter
    from afp_adapters.openvla.modeling import OpenVLAForActionPrediction

    folder, _ = layout
    out = tmp_path / "run"
    args = ["finetune", "--adapter", "openvla", "--dataset", str(toy_dataset()), "--pretrained", str(folder),
            "--masks", "feature", "--output-dir", str(out), "--steps", "3", "--batch-size", "2", "--seed", "0",
            "--no-progress", "--set", "afp.lam=1.0", "--set", "optim.lr=0.01", "--set", "log_every=1"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, (res.output, res.exception)
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and all(np.isfinite(r["action_loss"]) for r in rows)
    saved = out / "policy"
    from safetensors.torch import load_file

    lora = load_file(str(saved / "adapter_model.safetensors"))
    assert lora and any(float(v.abs().max()) > 0 for k, v in lora.items() if "lora_B" in k)  # training moved LoRA
    # config.json: the base's fields plus norm_stats for this dataset, with q01/q99 from its statistics
    meta = toy_meta()
    fields = json.loads((saved / "config.json").read_text())
    base_fields = json.loads((folder / "config.json").read_text())
    assert set(fields) == set(base_fields)
    key = meta.repo_id
    assert set(fields["norm_stats"]) == {"bridge_orig", key}
    stats = fields["norm_stats"][key]["action"]
    np.testing.assert_allclose(stats["q01"], np.asarray(meta.stats["action"]["q01"]).reshape(-1), rtol=1e-6)
    np.testing.assert_allclose(stats["q99"], np.asarray(meta.stats["action"]["q99"]).reshape(-1), rtol=1e-6)
    assert stats["mask"] == [True] * len(stats["q01"])
    assert (saved / "tokenizer.json").is_file() and (saved / "preprocessor_config.json").is_file()
    assert (saved / "modeling_prismatic.py").is_file()  # the base's own files travel along
    # the saved folder loads with afp's native class and answers predict_action(unnorm_key=...)
    model = OpenVLAForActionPrediction.from_pretrained(saved)
    adapter = OpenVLAAdapter()
    policy = adapter.load_policy(str(saved), meta)  # continues the same LoRA
    proc = adapter.processor(policy)
    raw = raw_batch(adapter, policy, (0,))
    b = adapter.preprocess(policy, raw)
    ids = torch.tensor([proc.prompt_ids(raw["task"][0])])
    act = model.predict_action(ids, unnorm_key=key, pixel_values=b["pixel_values"])
    assert act.shape == (len(stats["q01"]),)
    lo, hi = np.asarray(stats["q01"]), np.asarray(stats["q99"])
    assert np.all(act >= lo - 1e-6) and np.all(act <= hi + 1e-6)
    # the native model (LoRA merged on load) and the training policy agree on the next-token logits
    with torch.no_grad():
        a = model(input_ids=b["input_ids"], attention_mask=b["attention_mask"], pixel_values=b["pixel_values"]).logits
        p = policy(input_ids=b["input_ids"], attention_mask=b["attention_mask"], pixel_values=b["pixel_values"]).logits
    assert torch.allclose(a, p, atol=1e-4), (a - p).abs().max()
    with pytest.raises(Exception, match="unnorm_key"):
        model.predict_action(ids, unnorm_key="nope", pixel_values=b["pixel_values"])


def test_merge_lora_writes_full_weights_in_the_original_layout(layout, tmp_path):
    from afp_adapters.openvla.adapter import OpenVLAAdapter
    from afp_adapters.openvla.modeling import OpenVLAForActionPrediction

    folder, tensors = layout
    adapter = OpenVLAAdapter()
    meta = toy_meta()
    policy = adapter.load_policy(str(folder), meta, merge_lora=True)
    torch.manual_seed(1)
    with torch.no_grad():  # a trained LoRA: B away from zero
        for n, p in policy.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.05)
    out = tmp_path / "merged"
    adapter.save_policy(policy, str(out))
    assert not (out / "adapter_model.safetensors").exists()
    assert _names_shapes(out) == {k: tuple(v.shape) for k, v in tensors.items()}  # same names, same shapes
    fields, base_fields = json.loads((out / "config.json").read_text()), json.loads((folder / "config.json").read_text())
    assert set(fields) == set(base_fields)
    assert {k: v for k, v in fields.items() if k != "norm_stats"} == {k: v for k, v in base_fields.items()
                                                                     if k != "norm_stats"}
    assert meta.repo_id in fields["norm_stats"] and "bridge_orig" in fields["norm_stats"]
    merged = OpenVLAForActionPrediction.from_pretrained(out)
    b = adapter.preprocess(policy, raw_batch(adapter, policy, (0, 3)))
    with torch.no_grad():
        a = merged(input_ids=b["input_ids"], attention_mask=b["attention_mask"], pixel_values=b["pixel_values"]).logits
        p = policy(input_ids=b["input_ids"], attention_mask=b["attention_mask"], pixel_values=b["pixel_values"]).logits
    assert torch.allclose(a, p, atol=1e-4), (a - p).abs().max()
    # the stored tensors are new weights (LoRA folded in), under the layout's own names
    from safetensors import safe_open

    index = json.loads((out / "model.safetensors.index.json").read_text()) if (out / "model.safetensors.index.json").exists() else None
    file = out / (index["weight_map"]["language_model.model.layers.0.self_attn.q_proj.weight"] if index else "model.safetensors")
    with safe_open(str(file), framework="pt") as f:
        q0 = f.get_tensor("language_model.model.layers.0.self_attn.q_proj.weight")
    assert not torch.equal(q0, tensors["language_model.model.layers.0.self_attn.q_proj.weight"])
    # the merged folder is itself a base afp fine-tunes again (fresh LoRA)
    again = adapter.load_policy(str(out), meta)
    assert any("lora_A" in n for n, _ in again.named_parameters())


def test_finetune_without_a_checkpoint_stops_and_names_the_fix(tmp_path):
    from typer.testing import CliRunner

    from afp.cli.main import app
    res = CliRunner().invoke(app, ["finetune", "--adapter", "openvla", "--dataset", str(toy_dataset()),
                                   "--output-dir", str(tmp_path / "run"), "--steps", "1", "--no-progress"])
    assert res.exit_code == 2, (res.output, res.exception)
    lines = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "--pretrained" in lines[0] and "policy.tiny=true" in lines[0], res.stderr
    assert "Traceback" not in res.stderr


def test_finetune_cli_with_merge_lora_writes_the_original_layout(layout, tmp_path):
    """The CLI route to merged weights (policy.path, since the trainer gives load_policy no options yet)."""
    from typer.testing import CliRunner

    from afp.cli.main import app
    from afp_adapters.openvla.modeling import OpenVLAForActionPrediction

    folder, tensors = layout
    out = tmp_path / "run"
    res = CliRunner().invoke(app, [
        "finetune", "--adapter", "openvla", "--dataset", str(toy_dataset()), "--masks", "feature",
        "--output-dir", str(out), "--steps", "1", "--batch-size", "1", "--no-progress",
        "--set", f"policy.path={folder}", "--set", "policy.merge_lora=true"])
    assert res.exit_code == 0, (res.output, res.exception)
    saved = out / "policy"
    assert _names_shapes(saved) == {k: tuple(v.shape) for k, v in tensors.items()}
    assert not (saved / "adapter_model.safetensors").exists()
    model = OpenVLAForActionPrediction.from_pretrained(saved)
    assert toy_meta().repo_id in model.config.norm_stats

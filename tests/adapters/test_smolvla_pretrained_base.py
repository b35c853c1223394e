"""Fine-tuning from a saved SmolVLA base the way ``lerobot-train`` does it (issue 13, item 4).

The base is a tiny SmolVLA saved with normaliser statistics that differ from the toy dataset's and a
preprocessor that moves batches to ``cuda``. Loading it for fine-tuning through the adapter must give
processors that hold the *dataset's* statistics and the configured device, apply the rename map, keep the
run's own saved statistics on resume, and refuse a checkpoint that does not fill every tensor.
"""

from __future__ import annotations

import copy
import functools
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from vla_fixtures import one_thread, raw_batch, toy_meta  # noqa: F401 (fixture)

from afp.errors import UserError
from afp.kit.lerobot import CheckpointMismatchError, step_of
from afp_adapters.smolvla.adapter import SmolVLAAdapter

pytestmark = pytest.mark.usefixtures("one_thread")

KEYS = ("observation.state", "action")


def _shifted_meta():
    """The toy dataset's metadata with other state/action statistics (what a base was trained on)."""
    meta = copy.copy(toy_meta())
    meta.stats = copy.deepcopy(meta.stats)
    for k in KEYS:
        meta.stats[k]["mean"] = np.asarray(meta.stats[k]["mean"]) + 3.0
        meta.stats[k]["std"] = np.asarray(meta.stats[k]["std"]) * 5.0
    return meta


@functools.lru_cache(maxsize=1)
def _base_dir() -> Path:
    """A saved base: its statistics are not the dataset's and its preprocessor targets cuda."""
    import atexit
    import shutil
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="afp-smolvla-base-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    adapter = SmolVLAAdapter()
    torch.manual_seed(0)
    policy = adapter.build_policy(_shifted_meta(), {"tiny": True})
    with torch.no_grad():
        policy.model.action_out_proj.bias.add_(0.25)  # off the init, so a silent re-init shows
    base = root / "base"
    adapter.save_policy(policy, str(base))
    pre = json.loads((base / "policy_preprocessor.json").read_text())
    dev = next(s for s in pre["steps"] if s.get("registry_name") == "device_processor")
    dev["config"]["device"] = "cuda"  # a base saved on a GPU machine; loading it as-is fails on this CPU box
    (base / "policy_preprocessor.json").write_text(json.dumps(pre))
    return base


def _stats(pipeline, name: str, key: str) -> dict[str, torch.Tensor]:
    return step_of(pipeline, name)._tensor_stats[key]  # noqa: SLF001 - the tensors the step normalises with


def _assert_holds(pipeline, name: str, meta, keys=KEYS) -> None:
    for k in keys:
        got = _stats(pipeline, name, k)
        for s in ("mean", "std"):
            want = torch.as_tensor(np.asarray(meta.stats[k][s]), dtype=torch.float32)
            assert torch.allclose(got[s].cpu().reshape(want.shape), want), (name, k, s)


def test_fine_tuning_load_uses_the_dataset_statistics_and_device() -> None:
    base = _base_dir()
    adapter = SmolVLAAdapter()
    policy = adapter.load_policy(str(base), toy_meta(), device="cpu")
    assert policy.config.device == "cpu"
    assert float(policy.model.action_out_proj.bias.detach()[0]) != 0.0 and torch.equal(
        policy.model.action_out_proj.bias, load_file(base / "model.safetensors")["model.action_out_proj.bias"])
    pre, post = adapter.io.processors(policy)
    _assert_holds(pre, "normalizer_processor", toy_meta())
    _assert_holds(post, "unnormalizer_processor", toy_meta(), keys=("action",))
    assert step_of(pre, "device_processor").device == "cpu"
    # The batch the trainer sees is normalised with the dataset's statistics.
    raw = raw_batch(adapter, policy)
    batch = adapter.preprocess(policy, dict(raw))
    st = toy_meta().stats["observation.state"]
    mean, std = (torch.as_tensor(np.asarray(st[s]), dtype=torch.float32) for s in ("mean", "std"))
    assert torch.allclose(batch["observation.state"], (raw["observation.state"] - mean) / (std + 1e-8), atol=1e-5)
    assert adapter.describe(policy).tiny is True


def test_without_overrides_the_base_would_keep_its_own_statistics() -> None:
    """The check above can fail: LeRobot's plain pretrained load keeps the base's (shifted) statistics."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    base = _base_dir()
    cfg = PreTrainedConfig.from_pretrained(str(base))
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(base),
                                      preprocessor_overrides={"device_processor": {"device": "cpu"}})
    _assert_holds(pre, "normalizer_processor", _shifted_meta())


def test_resume_keeps_the_runs_saved_statistics(tmp_path: Path) -> None:
    base = _base_dir()
    adapter = SmolVLAAdapter()
    policy = adapter.load_policy(str(base), toy_meta(), device="cpu", resume=True)
    pre, post = adapter.io.processors(policy)
    _assert_holds(pre, "normalizer_processor", _shifted_meta())
    _assert_holds(post, "unnormalizer_processor", _shifted_meta(), keys=("action",))
    assert step_of(pre, "device_processor").device == "cpu"  # the device is still the configured one


def test_rename_map_renames_the_policy_inputs_and_the_batch() -> None:
    adapter = SmolVLAAdapter()
    rename = {"observation.images.top": "observation.images.front"}
    policy = adapter.load_policy(str(_base_dir()), toy_meta(), device="cpu", rename_map=rename)
    assert list(policy.config.image_features) == ["observation.images.front", "observation.images.wrist"]
    pre, _ = adapter.io.processors(policy)
    assert step_of(pre, "rename_observations_processor").rename_map == rename
    raw = {k: v for k, v in raw_batch(SmolVLAAdapter(), adapter.load_policy(str(_base_dir()), toy_meta(),
                                                                             device="cpu")).items()}
    batch = adapter.preprocess(policy, dict(raw))
    assert "observation.images.front" in batch and "observation.images.top" not in batch
    assert [v.camera for v in adapter.token_grid(policy, batch).views] == list(policy.config.image_features)


def _edited_copy(tmp_path: Path, edit) -> Path:
    import shutil

    out = tmp_path / "edited"
    shutil.copytree(_base_dir(), out)
    tensors = load_file(out / "model.safetensors")
    edit(tensors)
    save_file(tensors, out / "model.safetensors", metadata={"format": "pt"})
    return out


def test_a_base_with_a_missing_tensor_is_refused_with_its_name(tmp_path: Path) -> None:
    name = "model.vlm_with_expert.lm_expert.layers.1.self_attn.k_proj.weight"
    broken = _edited_copy(tmp_path, lambda t: t.pop(name))
    with pytest.raises(CheckpointMismatchError, match=rf"missing tensor '{name}'") as err:
        SmolVLAAdapter().load_policy(str(broken), toy_meta(), device="cpu")
    assert isinstance(err.value, UserError) and "\n" not in str(err.value)


def test_a_base_with_an_unexpected_tensor_is_refused_with_its_name(tmp_path: Path) -> None:
    broken = _edited_copy(tmp_path, lambda t: t.__setitem__("model.extra_head.weight", torch.zeros(2, 2)))
    with pytest.raises(CheckpointMismatchError, match=r"unexpected tensor 'model.extra_head.weight'"):
        SmolVLAAdapter().load_policy(str(broken), toy_meta(), device="cpu")


def test_a_load_that_left_random_weights_is_caught_by_the_value_check() -> None:
    """What pi0.5's from_pretrained does on a failed load (names and shapes agree, values are the init)."""
    from afp.kit.lerobot import verify_checkpoint_tensors

    policy = SmolVLAAdapter().load_policy(str(_base_dir()), toy_meta(), device="cpu")
    verify_checkpoint_tensors(policy, _base_dir())  # a real load passes
    with torch.no_grad():
        for p in policy.parameters():
            if p.dim() >= 2:
                p.normal_()
    with pytest.raises(CheckpointMismatchError, match="does not hold the checkpoint's values"):
        verify_checkpoint_tensors(policy, _base_dir())


def test_a_checkpoint_with_old_normaliser_buffers_is_told_to_migrate(tmp_path: Path) -> None:
    """Pre-0.4 LeRobot checkpoints kept the normalisers in the weights; lerobot ships a migration for them."""
    old = _edited_copy(tmp_path, lambda t: t.__setitem__("normalize_inputs.buffer_observation_state.mean",
                                                        torch.zeros(2)))
    with pytest.raises(CheckpointMismatchError, match="migrate_policy_normalization --pretrained-path"):
        SmolVLAAdapter().load_policy(str(old), toy_meta(), device="cpu")


def test_hub_ids_are_checked_through_the_cached_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A hub id resolves to the cached snapshot (offline here) and is verified like a local folder."""
    import shutil

    import huggingface_hub.constants as hc

    name = "model.action_out_proj.weight"
    broken = _edited_copy(tmp_path, lambda t: t.pop(name))
    cache = tmp_path / "hub"
    snap = cache / "models--local--smolvla_base" / "snapshots" / ("0" * 40)
    shutil.copytree(broken, snap)
    (cache / "models--local--smolvla_base" / "refs").mkdir()
    (cache / "models--local--smolvla_base" / "refs" / "main").write_text("0" * 40)
    monkeypatch.setattr(hc, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", True)
    with pytest.raises(CheckpointMismatchError, match=rf"missing tensor '{name}'"):
        SmolVLAAdapter().load_policy("local/smolvla_base", toy_meta(), device="cpu")


def test_afp_finetune_from_the_base_trains_and_saves_the_dataset_statistics(tmp_path: Path) -> None:
    """``afp finetune --pretrained BASE``: the trainer's load is the adapter's, so the run normalises with the
    dataset's statistics and its saved policy carries them (not the base's)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from typer.testing import CliRunner
    from vla_fixtures import toy_dataset

    from afp.cli.main import app

    out = tmp_path / "run"
    args = ["finetune", "--adapter", "smolvla", "--pretrained", str(_base_dir()), "--dataset", str(toy_dataset()),
            "--output-dir", str(out), "--steps", "2", "--batch-size", "2", "--seed", "0", "--no-progress",
            "--set", "afp.lam=1.0", "--set", "afp.mode=pcgrad", "--set", "log_every=1", "--set", "save_every=2"]
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output[-3000:]
    saved = out / "policy"
    cfg = PreTrainedConfig.from_pretrained(str(saved))
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(saved))
    _assert_holds(pre, "normalizer_processor", toy_meta())
    _assert_holds(post, "unnormalizer_processor", toy_meta(), keys=("action",))
    assert step_of(pre, "device_processor").device == "cpu"

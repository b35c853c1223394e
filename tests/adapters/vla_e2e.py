"""End-to-end helper: ``afp finetune`` on the toy dataset with a tiny policy, then resume, then reload."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from typer.testing import CliRunner
from vla_fixtures import select_action_on_frame, toy_dataset

# The tiny random-init policies' AFP gradient is ~1e-3 of the action gradient (measured: |g_act| ~ 10,
# |g_afp| ~ 0.003-0.03), so lambda is set to balance the two for an overfit run that shows both falling.
LAM, LR = 3000.0, 0.003


def run_finetune(adapter: str, out: Path, steps: int, *, resume: bool = False, extra: list[str] = ()) -> Any:
    from afp.cli.main import app

    args = ["finetune", "--adapter", adapter, "--dataset", str(toy_dataset()), "--output-dir", str(out),
            "--steps", str(steps), "--batch-size", "4", "--seed", "0", "--no-progress",
            "--set", "policy.tiny=true", "--set", f"afp.lam={LAM}", "--set", "afp.mode=pcgrad",
            "--set", f"optim.lr={LR}", "--set", "log_every=5", "--set", "save_every=15"]
    for e in extra:
        args += ["--set", e]
    if resume:
        args.append("--resume")
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output[-4000:]
    return result


def finetune_then_resume(adapter: str, out: Path, first: int, total: int) -> list[dict[str, Any]]:
    """``first`` steps, then ``--resume`` to ``total``: the saved files are there and the run learned."""
    run_finetune(adapter, out, steps=first)
    assert (out / "checkpoints").exists() and (out / "policy" / "model.safetensors").exists()
    run_finetune(adapter, out, steps=total, resume=True)
    return assert_pcgrad_run_learned(adapter, out, steps=total)


def read_log(out: Path) -> list[dict[str, Any]]:
    return [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines() if l.strip()]


def assert_pcgrad_run_learned(label: str, out: Path, steps: int) -> list[dict[str, Any]]:
    """The run logged every 5 steps up to ``steps``, both losses fell, PCGrad statistics are there."""
    rows = read_log(out)
    assert [r["step"] for r in rows] == list(range(5, steps + 5, 5))
    first, last = rows[0], rows[-1]
    print(f"{label} e2e: action_loss {first['action_loss']:.4f} -> {last['action_loss']:.4f}, "
          f"afp_loss {first['afp_loss']:.4f} -> {last['afp_loss']:.4f}, "
          f"projections {last['projections_total']}/{last['step']}")
    assert last["action_loss"] < first["action_loss"]
    assert last["afp_loss"] < first["afp_loss"]
    assert all("cosine" in r and "projection_rate" in r for r in rows)  # PCGrad statistics are logged
    assert json.loads((out / "summary.json").read_text())["steps"] == steps
    return rows


def lerobot_action(policy_dir: Path, frame_index: int = 2) -> Any:
    """Reload with LeRobot's own calls and answer select_action on one dataset frame."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(policy_dir))
    policy = get_policy_class(cfg.type).from_pretrained(str(policy_dir), config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(policy_dir))
    return policy, select_action_on_frame(policy, pre, post, frame_index)

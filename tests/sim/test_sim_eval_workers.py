"""`afp sim eval --workers N`: rollouts in spawned processes give the serial run's per-episode results."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch_threads import _one_thread  # noqa: F401 (autouse fixture)
from typer.testing import CliRunner

from afp.cli.sim import app
from afp.sim.evaluate import EvalError, map_in_workers

CAMS = ("agentview", "robot0_eye_in_hand")
SIZE = 48


# Workers run one torch thread; the serial run here does too (the autouse _one_thread), so even the last
# float bits agree. (With a different thread count the policy's reductions may round differently: the
# per-episode outcomes agree, the frames of a long rollout may then differ by a pixel level.)


@pytest.fixture(scope="module")
def tiny_act(tmp_path_factory) -> Path:
    """A randomly initialised small ACT with made-up normalisation stats, saved the way LeRobot saves policies."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    inputs = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)) for c in CAMS}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (9,))
    cfg = ACTConfig(
        input_features=inputs, output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        chunk_size=4, n_action_steps=2, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
        n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu",
    )  # fmt: skip
    stats = {f"observation.images.{c}": {"mean": np.full((3, 1, 1), 0.5), "std": np.full((3, 1, 1), 0.25)} for c in CAMS}
    stats["observation.state"] = {"mean": np.zeros(9), "std": np.ones(9)}
    stats["action"] = {"mean": np.zeros(7), "std": np.full(7, 0.5)}  # actions of size ~1: the arm visibly moves
    torch.manual_seed(0)
    policy = ACTPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    path = tmp_path_factory.mktemp("policy") / "act"
    for part in (policy, pre, post):
        part.save_pretrained(path)
    return path


def _eval(policy: Path, out: Path, workers: int) -> dict:
    args = ["eval", "--policy", str(policy), "--task", "lift", "--setting", "ood", "--episodes", "3", "--seed", "21",
            "--horizon", "4", "--out", str(out), "--workers", str(workers)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    return json.loads((out / "results.json").read_text())


def test_two_workers_give_the_serial_per_episode_results(tiny_act, tmp_path):
    t0 = time.perf_counter()
    serial = _eval(tiny_act, tmp_path / "w1", 1)
    t1 = time.perf_counter()
    parallel = _eval(tiny_act, tmp_path / "w2", 2)
    print(f"workers=1 {t1 - t0:.1f}s, workers=2 {time.perf_counter() - t1:.1f}s (including process start)")
    assert serial["workers"] == 1 and parallel["workers"] == 2
    assert [r["seed"] for r in parallel["rollouts"]] == [21, 22, 23]  # sorted by episode, whatever finished first
    for key in ("episodes", "successes", "success_rate", "wilson95", "cameras", "image_size"):
        assert serial[key] == parallel[key], key
    assert serial["rollouts"] == parallel["rollouts"]  # success, steps, distractors, strip name per episode
    for r in serial["rollouts"]:
        # The strips are frames of each trajectory: equal bytes mean equal rollouts, step by step.
        a, b = (tmp_path / w / r["strip"] for w in ("w1", "w2"))
        assert a.read_bytes() == b.read_bytes(), r["strip"]
    # The policy really acts: the frames of one rollout change as the arm moves.
    from PIL import Image

    strip = np.asarray(Image.open(tmp_path / "w1" / serial["rollouts"][0]["strip"]))
    assert not np.array_equal(strip[:SIZE, :SIZE], strip[:SIZE, -SIZE:])


def test_a_dying_worker_is_an_error_not_a_hang():
    t0 = time.perf_counter()
    with pytest.raises(EvalError, match="worker process died"):
        map_in_workers(os._exit, [(3,), (3,)], workers=2)
    assert time.perf_counter() - t0 < 60
    # a worker's own exception comes back as itself
    with pytest.raises(ValueError, match="invalid literal"):
        map_in_workers(int, [("12",), ("x",)], workers=2)


def test_bad_worker_count_is_a_usage_error(tiny_act, tmp_path):
    r = CliRunner().invoke(app, ["eval", "--policy", str(tiny_act), "--task", "lift", "--workers", "0", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--workers must be >= 1" in r.output


def test_rollout_overrides_change_how_chunks_are_executed(tiny_act):
    """``n_action_steps=1`` re-plans every step: the saved policy (chunks of 4, 2 executed) then runs its
    model once per action instead of once per 2 actions, with the same weights."""
    from afp.sim.evaluate import load_policy_for_eval

    batch = {f"observation.images.{c}": torch.rand(1, 3, SIZE, SIZE) for c in CAMS}
    batch["observation.state"] = torch.zeros(1, 9)

    def model_calls(overrides: dict) -> tuple[int, torch.Tensor]:
        loaded = load_policy_for_eval(tiny_act, overrides=overrides)
        calls = []
        loaded.policy.model.register_forward_hook(lambda *a: calls.append(1))
        loaded.policy.reset()
        with torch.no_grad():
            first = loaded.policy.select_action(dict(batch))
            for _ in range(3):
                loaded.policy.select_action(dict(batch))
        return len(calls), first

    saved, a = model_calls({})
    replan, b = model_calls({"n_action_steps": 1})
    assert (saved, replan) == (2, 4)
    assert torch.equal(a, b)  # the same weights: the first action is the same


def test_a_rollout_records_the_overrides_it_ran_with(tiny_act, tmp_path):
    from afp.sim.evaluate import evaluate_policy

    rep = evaluate_policy(tiny_act, "lift", "ood", 1, 21, tmp_path, horizon=2, overrides={"n_action_steps": 1})
    assert rep.overrides == {"n_action_steps": 1}
    assert json.loads((tmp_path / "results.json").read_text())["overrides"] == {"n_action_steps": 1}


@pytest.mark.parametrize("overrides, words", [
    ({"chunk_size": 2}, "only the inference fields"),  # an architecture field: the weights would not fit
    ({"n_action_steps": 5}, "between 1 and the policy's chunk_size 4"),
    ({"n_action_steps": 0}, "whole number >= 1"),
    ({"temporal_ensemble_coeff": 0.01}, "needs n_action_steps=1"),
])
def test_bad_rollout_overrides_are_named(tiny_act, tmp_path, overrides, words):
    from afp.sim.evaluate import evaluate_policy

    for workers in (1, 2):  # refused in this process, before any worker would start
        with pytest.raises(EvalError, match=words) as e:
            evaluate_policy(tiny_act, "lift", "ood", 2, 21, tmp_path / f"w{workers}", workers=workers, horizon=2,
                            overrides=overrides)
        assert "damaged" not in str(e.value)  # the override is named, not the saved policy blamed


def test_overrides_are_checked_in_a_fresh_process(tiny_act, tmp_path):
    """Before the workers start, the saved config is read in a process that has not imported LeRobot's
    policies yet (the real `afp demo` run failed there: "Policy type 'act' is not registered")."""
    import subprocess
    import sys

    code = ("from afp.sim.evaluate import EvalError, evaluate_policy\n"
            "try:\n"
            f"    evaluate_policy({str(tiny_act)!r}, 'lift', 'ood', 2, 21, {str(tmp_path / 'w')!r}, workers=2, horizon=2,\n"
            "                    overrides={'n_action_steps': 5})\n"
            "except EvalError as e:\n"
            "    print('refused:', e)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert "refused: n_action_steps=5 must be between 1" in r.stdout, r.stderr[-2000:]

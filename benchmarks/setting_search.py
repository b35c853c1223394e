"""Search for a demo setting where *direct* fine-tuning succeeds in distribution (issue #16): direct runs only.

Each candidate is a set of ``afp demo`` overrides (task, steps, demonstrations, image size, ...). For each,
this runs the demo's own stages for the direct policy only (collect the ID training set, fine-tune with
AFP off, closed-loop rollouts in ID and OOD on the demo's scene seeds) and records success with Wilson
intervals and the wall time of every stage. No AFP run happens here: the setting is chosen from these
numbers and committed before any AFP run on it.

    python benchmarks/setting_search.py --out runs/setting_search --json docs/results/setting_search.json \\
        --candidate reach700 'data.task=reach_cue' --candidate lift1500 'policy.steps=1500'

A candidate is ``NAME key=value ...`` (``--set`` syntax of ``afp demo``); ``--rollouts`` sets eval.episodes.
Resumable: a finished candidate (its JSON row) is skipped when rerun into the same ``--out``. A candidate
that changes only the rollout plan (``eval.horizon=120``) rolls out an earlier candidate's policy.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from afp.config import parse_set
from afp.constants import MASK_STORE_DIRNAME
from afp.demo.config import demo_config
from afp.demo.pipeline import DemoPaths, _eval_stage, collect_stage, finetune_stage, machine_facts


def _training_key(config: dict) -> str:
    """What decides the trained policy: everything but the rollout plan (``eval``) and the preset label."""
    return json.dumps({k: v for k, v in config.items() if k not in ("eval", "preset")}, sort_keys=True)


def run_candidate(name: str, sets: list[str], out: Path, rollouts: int, finished: list[dict]) -> dict:
    """Collect, fine-tune direct, roll out. A candidate that differs from a finished one only in ``eval.*``
    (the rollout horizon, say) rolls out that candidate's policy instead of training the same one again."""
    cfg = demo_config(False, parse_set([*sets, f"eval.episodes={rollouts}"]))
    paths = DemoPaths(out / name, eval_settings=("id", "ood"))
    config = cfg.model_dump(mode="json")
    row: dict = {"name": name, "sets": sets, "config": config, "machine": machine_facts(), "wall_s": {}}
    def policy_of(r: dict) -> Path:  # a reused row points at the candidate that trained its policy
        return out / r.get("policy_of", r["name"]) / "finetune" / "direct" / "policy"

    same = next((r for r in finished if _training_key(r["config"]) == _training_key(config) and policy_of(r).is_dir()),
                None)
    if same is not None:
        row["policy_of"] = same.get("policy_of", same["name"])
        row["finetune"] = same["finetune"]
        policy = str(policy_of(same))
        print(f"  same training as {row['policy_of']}: rolling out its policy", flush=True)
    else:
        t0 = time.perf_counter()
        d = cfg.data
        row["collect"] = collect_stage(d, paths.train_set, d.train_episodes, d.train_seed, "id")
        row["wall_s"]["collect"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        # AFP off; the ground-truth masks are read only to monitor L_AFP, as in the demo's direct run.
        ft = finetune_stage(cfg, paths, "direct", str(paths.train_set / MASK_STORE_DIRNAME))
        row["finetune"] = {k: ft[k] for k in ("steps", "first", "last")}
        row["wall_s"]["finetune"] = round(time.perf_counter() - t0, 1)
        policy = ft["policy"]
    for setting in ("id", "ood"):
        t0 = time.perf_counter()
        ev = _eval_stage(cfg, paths, "direct", setting, policy)
        row[f"eval_{setting}"] = {k: ev[k] for k in ("successes", "episodes", "success_rate", "wilson95")}
        row[f"eval_{setting}"]["per_episode"] = [bool(r["success"]) for r in ev.get("rollouts", [])]
        row["wall_s"][f"eval_{setting}"] = round(time.perf_counter() - t0, 1)
    row["wall_s"]["total"] = round(sum(row["wall_s"].values()), 1)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/setting_search"))
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--candidate", nargs="+", action="append", metavar=("NAME", "KEY=VALUE"), required=True)
    args = ap.parse_args()
    rows = json.loads(args.json.read_text())["candidates"] if args.json.exists() else []
    done = {r["name"] for r in rows}
    for name, *sets in args.candidate:
        if name in done:
            print(f"{name}: done, skipped")
            continue
        print(f"== {name}: {' '.join(sets) or '(demo defaults)'}", flush=True)
        row = run_candidate(name, sets, args.out, args.rollouts, rows)
        rows.append(row)
        i, o = row["eval_id"], row["eval_ood"]
        print(f"{name}: ID {i['successes']}/{i['episodes']}, OOD {o['successes']}/{o['episodes']}, "
              f"wall {row['wall_s']}", flush=True)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"machine": machine_facts(), "rollouts": args.rollouts,
                                         "note": "direct fine-tuning only; no AFP run", "candidates": rows}, indent=2))


if __name__ == "__main__":
    main()

"""Measure how often each scripted expert solves its task (what ``afp sim tasks`` reports)."""

from __future__ import annotations

import time
from typing import Callable, Sequence

from afp.sim.scene import SETTINGS


def measure_expert(
    task_name: str,
    episodes: int,
    seed: int = 0,
    on_episode: Callable[[str, int, bool], None] | None = None,
    settings: Sequence[str] = SETTINGS,
) -> dict:
    """Run the expert on seeds ``seed .. seed+episodes-1`` in each setting; return counts and timing."""
    from afp.sim.episode import make_env, run_expert
    from afp.sim.tasks import get_task

    task = get_task(task_name)
    env = make_env(task)
    out: dict = {"episodes": episodes, "seed": seed}
    try:
        for setting in settings:
            t0 = time.perf_counter()
            ok = 0
            for s in range(seed, seed + episodes):
                success = run_expert(env, task, s, setting).success
                ok += int(success)
                if on_episode is not None:
                    on_episode(setting, s, success)
            out[setting] = {"successes": ok, "rate": ok / episodes, "seconds_per_episode": (time.perf_counter() - t0) / episodes}
    finally:
        env.close()
    return out

"""``--data ood=sim:lift_cue``: diagnosis frames straight from the simulator, with ground-truth masks.

The spec ``sim:TASK[:EPISODES[:SIZE[:SEED]]]`` collects that many scripted episodes of TASK in the
setting named by the label (``id`` or ``ood``) into ``<out>/sim_data/<label>`` (a LeRobot dataset with
its mask store), once; later runs with the same spec reuse it. ID and OOD labels with the same seed get
the same layouts, the OOD ones with distractors, so the two settings differ only by the distractors.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from afp.diagnose import DiagnoseError

SIM_PREFIX = "sim:"
DEFAULT_EPISODES, DEFAULT_SIZE, DEFAULT_SEED = 4, 96, 2000


@dataclass(frozen=True)
class SimSource:
    task: str
    setting: str
    episodes: int = DEFAULT_EPISODES
    size: int = DEFAULT_SIZE
    seed: int = DEFAULT_SEED


def is_sim_spec(value: str) -> bool:
    return value.startswith(SIM_PREFIX)


def parse_sim_spec(label: str, value: str) -> SimSource:
    """``sim:lift_cue:4:96:2000`` under label ``ood`` -> SimSource; the label must be a setting."""
    parts = value[len(SIM_PREFIX):].split(":")
    if not parts[0]:
        raise DiagnoseError(f"--dataset {label}={value}: name a task, e.g. {label}=sim:lift_cue (see `afp sim tasks`)")
    from afp.sim.scene import ALL_SETTINGS

    if label not in ALL_SETTINGS:
        raise DiagnoseError(f"--dataset {label}={value}: a sim source needs a scene setting as its label "
                            f"({', '.join(ALL_SETTINGS)}), got {label!r}")
    if len(parts) > 4:
        raise DiagnoseError(f"--dataset {label}={value}: expected sim:TASK[:EPISODES[:SIZE[:SEED]]]")
    try:
        nums = [int(p) for p in parts[1:]]
    except ValueError as e:
        raise DiagnoseError(f"--dataset {label}={value}: EPISODES, SIZE and SEED must be integers") from e
    defaults = [DEFAULT_EPISODES, DEFAULT_SIZE, DEFAULT_SEED]
    episodes, size, seed = nums + defaults[len(nums):]
    return SimSource(parts[0], label, episodes, size, seed)


def materialise(source: SimSource, root: Path, cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")) -> str:
    """Collect the episodes (once) and return the dataset path."""
    from afp.sim.collect import CollectConfig, collect
    from afp.sim.tasks import get_task

    out = root / source.setting
    stamp = root / f"{source.setting}.source.json"
    want = {"task": get_task(source.task).name, "setting": source.setting, "episodes": source.episodes,
            "size": source.size, "seed": source.seed, "cameras": list(cameras), "parts": "all"}
    if stamp.exists() and out.exists() and json.loads(stamp.read_text()) == want:
        return str(out)
    stamp.unlink(missing_ok=True)
    collect(CollectConfig(want["task"], source.episodes, source.setting, cameras, source.size, source.seed, parts=("all",)),
            out, overwrite=True)
    stamp.write_text(json.dumps(want, indent=2))
    return str(out)

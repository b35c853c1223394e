"""Named, timed, resumable stages: what lets a 15-minute demo survive Ctrl-C without redoing finished work.

Each stage's result (a JSON-able dict) and wall time are written to ``<out>/stages.json`` the moment it
finishes. Running the same demo again (same config fingerprint) returns the stored results of finished
stages at once and runs only the rest; a different config in the same folder is refused, because mixing
two configurations in one report would misreport both.

The record is written atomically and fsynced (temporary file, fsync, rename, folder fsync) after the
stage's own outputs, so it never names a stage whose results a power loss could take back; a full disk
raises :class:`~afp.atomic.DiskFullError` with the previous record intact. Temporaries of a killed write
are removed when the runner starts.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

from afp.atomic import atomic_write_text, remove_stale_temps
from afp.errors import UserError


class DemoStateError(UserError, RuntimeError):
    """The output folder belongs to another demo configuration."""


STAGES_FILE = "stages.json"
#: Files a demo or study writes (atomically) at the top of its folder.
TOP_LEVEL_FILES = (STAGES_FILE, "report.json", "report.html", "demo_config.json", "study_config.json")


class StageRunner:
    def __init__(self, out: Path, fingerprint: str, total: int, log: Callable[[str], None] = print) -> None:
        self.out = out
        self.path = out / STAGES_FILE
        # The atomic writer's temporaries (".NAME.xxxxxxxx.tmp") of the files written into the folder itself:
        # a SIGKILL during a write leaves one (the demo fault campaign found `.report.json.*.tmp`).
        remove_stale_temps(out, tuple(f".{name}." for name in TOP_LEVEL_FILES))
        self.total = total
        self.log = log
        self.index = 0
        self.state: dict[str, Any] = {"fingerprint": fingerprint, "stages": {}}
        if self.path.exists():
            try:
                saved = json.loads(self.path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise DemoStateError(f"{self.path} is corrupt ({e}); delete it or pass --fresh") from e
            if not isinstance(saved, dict) or not isinstance(saved.get("stages"), dict):
                raise DemoStateError(f"{self.path} is not a stage record; delete it or pass --fresh")
            if saved.get("fingerprint") != fingerprint:
                raise DemoStateError(
                    f"{out} holds a run with another configuration; pass --fresh to start over there, "
                    "or choose another --out"
                )
            self.state = saved

    @property
    def stages(self) -> dict[str, Any]:
        return self.state["stages"]

    def run(self, name: str, title: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """Run ``fn`` unless this stage already finished; record its result and wall time."""
        self.index += 1
        head = f"[{self.index}/{self.total}] {title}"
        done = self.stages.get(name)
        if done is not None:
            self.log(f"{head}: done earlier ({done['seconds']:.0f} s), reusing its results")
            return done["result"]
        self.log(f"{head} ...")
        t0 = time.perf_counter()
        result = fn()
        seconds = time.perf_counter() - t0
        self.stages[name] = {"title": title, "seconds": seconds, "result": result}
        atomic_write_text(self.path, json.dumps(self.state, indent=2))
        self.log(f"{head}: {seconds:.0f} s")
        return result

    def adopt(self, name: str, title: str, seconds: float, result: dict[str, Any], *, where: str) -> None:
        """Record stage ``name`` as finished on ``where`` (the gpu preset's fine-tunes, run on a device
        machine); its outputs must already be in place. A stage recorded already is refused, not overwritten."""
        if name in self.stages:
            raise DemoStateError(f"stage {name} is recorded already in {self.path}; it is not replaced")
        self.stages[name] = {"title": title, "seconds": seconds, "result": result, "where": where}
        atomic_write_text(self.path, json.dumps(self.state, indent=2))

    def wall_times(self) -> list[dict[str, Any]]:
        return [{"stage": k, "title": v["title"], "seconds": v["seconds"], **({"where": v["where"]} if v.get("where") else {})}
                for k, v in self.stages.items()]

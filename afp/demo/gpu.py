"""The ``gpu`` preset's hand-off: the demo's fine-tunes run on a device machine, everything else here.

Why this shape (sizes measured on the default demo, 2026-12-24): the simulator cannot travel (robosuite's
wheel alone is 157 MB, and a device call carries at most 64 MiB with the code), so the collects, the masker,
the diagnosis and the rollouts stay here. What must travel is the fine-tuning set (39 MB of parquet), its
mask store (86 MB, 23 MB as xz), and the wheels the device image lacks (LeRobot and what importing ACT
pulls in: 50 MB, 40 of them PyAV). A call brings back at most 8 files of 16 MiB, 64 MiB together, and one
ACT policy is 46 MB, so each policy comes back in its own call. The steps:

1. :func:`pack` (here, after ``afp demo --preset gpu`` stopped before its first fine-tune): splits what
   must travel into parts, packs the parts into loads that each fit one call, writes ``.gpu/load<k>/``
   and prints the calls to make.
2. ``receive`` (there, ``scripts/gpu_demo.sh receive``, one call per load): the load's files move into
   ``.gpu/in`` (the first load's wheels are installed into ``.gpu/site``); it checks what arrived and,
   once the code can import, names the GPU.
3. :func:`run_device` (there, in the last load's call): checks every artifact's sha256, unpacks, runs all
   fine-tunes at once (one process each, on the one GPU), stops them if the first ``probe_steps`` steps
   project past the budget (and says the rate it measured), and packs each run folder, without its
   checkpoints, into parts. The first run's parts go to ``$OUT``; :func:`fetch` sends each further run's in
   its own call.
4. :func:`unpack` (here): checks the parts, puts the run folders into the demo folder and records the
   fine-tune stages with the device's facts, so rerunning ``afp demo --preset gpu`` diagnoses and rolls
   out the policies here.

Files persist on the device only while it stays warm (30 s after a call), so the calls are made back to back.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from pathlib import Path
from typing import Any, Callable

from afp.errors import UserError

#: What the device image lacks of the packages a fine-tune imports (the image's list: the device tool's
#: KINDS.md, 2026-11-17; imported: ``sys.modules`` after a two-step ACT fine-tune here). Carried at this
#: machine's versions, installed with ``--no-deps``: the image's own torch, numpy and transformers are used.
DEVICE_MISSING = (
    "lerobot", "draccus", "mergedeep", "pydantic", "pydantic_core", "annotated_types", "typing_inspection",
    "datasets", "dill", "multiprocess", "diffusers", "gymnasium", "farama_notifications", "av", "toml", "jsonlines",
)  # fmt: skip
CALL_BYTES = 64 * 2**20  # what one device call carries, the working tree included
RETURN_FILE_BYTES = 15 * 2**20  # under the 16 MiB a returned file may have
RETURN_CALL_FILES = 8
MARGIN = 2**20
PLAN = "plan.json"
GPU_DIR = ".gpu"
HANDOFF = "gpu_handoff.json"  # in the demo folder: which pack its returned runs must come from
CALL_LIMIT_S = 600  # one device command at most
RETURN_RESERVE_S = 60  # of the run call, kept for packing the runs and the transfer back


class HandoffError(UserError):
    """The hand-off cannot go on as asked; the message names what to do."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _split(path: Path, part_bytes: int) -> list[Path]:
    """``path`` cut into ``path.partNN`` files of at most ``part_bytes``; ``path`` is removed."""
    parts = []
    with path.open("rb") as f:
        for i, block in enumerate(iter(lambda: f.read(part_bytes), b"")):
            part = path.with_name(f"{path.name}.part{i:02d}")
            part.write_bytes(block)
            parts.append(part)
    path.unlink()
    return parts


def _join(parts: list[Path], out: Path, sha256: str) -> None:
    absent = [p.name for p in parts if not p.is_file()]
    if absent:
        raise HandoffError(f"{out.name.strip('.')}: part(s) {', '.join(absent)} did not arrive; fetch that call again, back to back")
    with out.open("wb") as f:
        for p in parts:
            with p.open("rb") as src:
                shutil.copyfileobj(src, f)
    if _sha256(out) != sha256:
        out.unlink()
        raise HandoffError(f"{out.name}: its parts do not add up to what was packed (sha256 differs); pack and send it again")


def _tar(out: Path, members: dict[str, Path], *, xz: bool, exclude: tuple[str, ...] = ()) -> None:
    def keep(info: tarfile.TarInfo) -> tarfile.TarInfo | None:
        return None if any(part in exclude for part in Path(info.name).parts) else info

    opened = tarfile.open(out, "w:xz", preset=6) if xz else tarfile.open(out, "w")
    with opened as tar:
        for arcname, path in members.items():
            tar.add(path, arcname=arcname, filter=keep)


def _extract(archive: Path, into: Path) -> None:
    with tarfile.open(archive) as tar:
        tar.extractall(into, filter="data")


def tree_bytes(repo: Path) -> int:
    """What of ``repo`` travels with every call besides the carried paths: tracked and untracked-not-ignored files."""
    try:
        names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=repo,
                               check=True, capture_output=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError) as e:
        raise HandoffError(f"{repo} is not a git checkout ({e}); pack from the repository the device calls send") from e
    return sum((repo / n).stat().st_size for n in names if n and (repo / n).is_file())


def _load_demo(demo: Path) -> tuple[Any, Any]:
    from afp.demo.config import DemoConfig
    from afp.demo.stages import STAGES_FILE

    cfg_file, stages_file = demo / "demo_config.json", demo / STAGES_FILE
    if not cfg_file.is_file() or not stages_file.is_file():
        raise HandoffError(f"{demo} holds no demo; run `afp demo --preset gpu --out {demo}` first (it stops before the fine-tunes)")
    cfg = DemoConfig.model_validate(json.loads(cfg_file.read_text()))
    stages = json.loads(stages_file.read_text())
    if stages.get("fingerprint") != cfg.fingerprint():
        raise HandoffError(f"{demo}: demo_config.json and stages.json disagree; rerun `afp demo --preset gpu --out {demo}`")
    return cfg, stages["stages"]


def _wheels(cache: Path, log: Callable[[str], None]) -> list[Path]:
    """The wheels of :data:`DEVICE_MISSING` at this machine's versions, downloaded once into ``cache``."""
    from importlib.metadata import PackageNotFoundError, version

    cache.mkdir(parents=True, exist_ok=True)
    try:
        pins = [f"{name}=={version(name)}" for name in DEVICE_MISSING]
    except PackageNotFoundError as e:
        raise HandoffError(f"{e.name} is not installed here, so its wheel cannot be matched; run bash scripts/setup.sh") from e
    def key(pin: str) -> str:  # a wheel's file name starts "<name>-<version>-", the name with underscores
        name, ver = pin.split("==")
        return f"{name.replace('-', '_').lower()}-{ver}-"

    have = {w.name.lower() for w in cache.glob("*.whl")}
    want = [p for p in pins if not any(h.startswith(key(p)) for h in have)]
    if want:
        log(f"downloading {len(want)} wheels for the device (Python 3.12, x86-64) into {cache}")
        cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "--python-version", "3.12",
               "--implementation", "cp", "--platform", "manylinux_2_28_x86_64", "--platform", "manylinux_2_17_x86_64",
               "--platform", "manylinux2014_x86_64", "-d", str(cache), *want]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
            raise HandoffError(f"pip could not download the device's wheels ({tail}); check the package registry, then pack again")
    keys = [key(p) for p in pins]
    return sorted(w for w in cache.glob("*.whl") if any(w.name.lower().startswith(k) for k in keys))


def pack(demo: Path, repo: Path, *, wheels: bool = True, budget_s: int = 480, probe_steps: int = 200,
         into: Path | None = None, call_bytes: int = CALL_BYTES, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Pack what the fine-tunes of ``demo`` need into ``repo/.gpu/load<k>/`` (or ``into``) and return the plan
    (also written into every load). ``wheels=False`` leaves the wheels out (a device that has the packages).
    The loads are built beside and renamed into place at the end: a failed pack leaves the previous one."""
    import uuid

    from afp.atomic import atomic_write_text
    from afp.constants import MASK_STORE_DIRNAME
    from afp.demo.pipeline import DemoPaths, finetune_stages

    if not 0 < budget_s <= CALL_LIMIT_S - RETURN_RESERVE_S:
        raise HandoffError(f"--budget {budget_s}: the fine-tunes get 1 to {CALL_LIMIT_S - RETURN_RESERVE_S} s of the "
                           f"{CALL_LIMIT_S} s call (the rest unpacks and returns them)")
    if probe_steps < 1:
        raise HandoffError(f"--probe-steps {probe_steps}: give at least 1")
    cfg, done = _load_demo(demo)
    if not cfg.policy.device.startswith("cuda"):
        raise HandoffError(f"{demo} fine-tunes on {cfg.policy.device}, not on a CUDA device; hand off a demo of "
                           "--preset gpu (or one run with --set policy.device=cuda)")
    missing = [n for n in _names_before_finetune(cfg) if n not in done]
    if missing:
        raise HandoffError(f"{demo}: stage(s) {missing} have not run; run `afp demo --preset gpu --out {demo}` first")
    runs = [r for r in finetune_stages(cfg) if r["name"] not in done]
    if not runs:
        raise HandoffError(f"{demo}: every fine-tune stage is recorded already; rerun `afp demo --preset gpu --out {demo}` to go on")
    code = tree_bytes(repo)
    capacity = call_bytes - code - MARGIN
    if capacity < 64 * 1024:
        raise HandoffError(f"the working tree is {code / 2**20:.1f} MiB, which leaves no room in a {call_bytes / 2**20:.0f} MiB "
                           "call; remove untracked files that git does not ignore from the checkout")
    paths = DemoPaths(demo)
    masks = paths.training_masks(cfg.masks)
    gpu = into or repo / GPU_DIR
    building = gpu.with_name(gpu.name + ".building")
    shutil.rmtree(building, ignore_errors=True)
    try:
        wheel_files = _wheels(repo / ".whl-device", log) if wheels else []
        wheel_bytes = sum(w.stat().st_size for w in wheel_files)
        if wheel_bytes > capacity:
            raise HandoffError(f"the device's wheels are {wheel_bytes / 2**20:.0f} MiB, more than the {capacity / 2**20:.0f} "
                               "MiB one call carries beside the code; they cannot be sent")
        work = building / "packing"
        work.mkdir(parents=True)
        log("packing the fine-tuning set and its masks (xz; a minute or two)")
        train_members = {f"data/{paths.train_set.name}/{c.name}": c for c in sorted(paths.train_set.iterdir())
                         if c.name != MASK_STORE_DIRNAME}
        built = {"train.tar": lambda f: _tar(f, train_members, xz=False),
                 "masks.tar.xz": lambda f: _tar(f, {str(masks.relative_to(demo)): masks}, xz=True,
                                                exclude=("writers.lock", "index.lock"))}
        # Loads: the wheels first (the first receive installs them), then the artifacts as one stream of bytes
        # cut wherever a load is full, so no call carries less than it could.
        loads: list[list[Path]] = [list(wheel_files)]
        room, least = capacity - wheel_bytes, min(MARGIN, capacity // 4)
        artifacts: list[dict[str, Any]] = []
        for name, build in built.items():
            f = work / name
            build(f)
            parts = []
            with f.open("rb") as src:
                while True:
                    if room < least:
                        loads.append([])
                        room = capacity
                    block = src.read(room)
                    if not block:
                        break
                    part = work / f"{name}.part{len(parts):02d}"
                    part.write_bytes(block)
                    parts.append(part.name)
                    loads[-1].append(part)
                    room -= len(block)
            artifacts.append({"name": name, "bytes": f.stat().st_size, "sha256": _sha256(f), "parts": parts})
            f.unlink()
        loads = [load for load in loads if load]
        plan = {
            "handoff": uuid.uuid4().hex, "fingerprint": cfg.fingerprint(), "demo": str(demo.resolve()),
            "config": cfg.model_dump(mode="json"), "runs": runs, "artifacts": artifacts,
            "wheels": [w.name for w in wheel_files], "loads": len(loads), "budget_s": budget_s,
            "probe_steps": probe_steps, "capacity_bytes": capacity,
        }  # fmt: skip
        for k, load in enumerate(loads, 1):
            folder = building / f"load{k}"
            folder.mkdir()
            for src in load:
                (shutil.copy2 if src.suffix == ".whl" else shutil.move)(src, folder / src.name)
            (folder / PLAN).write_text(json.dumps(plan, indent=2))
        shutil.rmtree(work)
        shutil.rmtree(gpu, ignore_errors=True)
        building.rename(gpu)
    except BaseException:
        shutil.rmtree(building, ignore_errors=True)
        raise
    # The demo remembers this pack: runs returned from another pack (other data, same config) are refused.
    atomic_write_text(demo / HANDOFF, json.dumps({"handoff": plan["handoff"], "artifacts": artifacts}, indent=2))
    plan["calls"] = device_calls(plan)
    for line in plan["calls"]:
        log(line)
    return plan


def _names_before_finetune(cfg: Any) -> list[str]:
    from afp.demo.pipeline import stage_names

    names = stage_names(cfg)
    first = next(i for i, n in enumerate(names) if n.startswith("finetune_"))
    return names[:first]


def device_calls(plan: dict[str, Any]) -> list[str]:
    """The device calls, in order, made back to back (the device forgets its files 30 s after a call)."""
    n = plan["loads"]
    calls = []
    for k in range(1, n + 1):
        cmd = ("export AFP_CALL_T0=$(date +%s); bash scripts/gpu_demo.sh receive && bash scripts/gpu_demo.sh run"
               if k == n else "bash scripts/gpu_demo.sh receive")
        calls.append(f"device call {k}: carry ['{GPU_DIR}/load{k}'], command '{cmd}', timeout_s {CALL_LIMIT_S if k == n else 300}")
    for i, r in enumerate(plan["runs"][1:], 1):
        calls.append(f"device call {n + i}: command 'bash scripts/gpu_demo.sh fetch {r['name']}', timeout_s 120")
    calls.append(f"then here: python scripts/gpu_demo.py unpack {plan['demo']} FILES_AT... (the files_at of calls {n} "
                 f"to {n + len(plan['runs']) - 1}), and rerun afp demo with the same --preset and --out")
    return calls


# ---- device side -----------------------------------------------------------------------------------------------

def _device_plan(gpu: Path) -> dict[str, Any]:
    f = gpu / "in" / PLAN
    if not f.is_file():
        raise HandoffError(f"no {PLAN} in {gpu / 'in'}: send the loads first (bash scripts/gpu_demo.sh receive in each load's call)")
    return json.loads(f.read_text())


def receive(gpu: Path, log: Callable[[str], None] = print, *, check_imports: bool = True) -> dict[str, Any]:
    """Take in the loads that arrived (``scripts/gpu_demo.sh`` moved them into ``gpu/in``) and say what is still missing."""
    plan = _device_plan(gpu)
    have = {p.name for p in (gpu / "in").iterdir()}
    want = {name for a in plan["artifacts"] for name in a["parts"]} | set(plan["wheels"])
    missing = sorted(want - have)
    facts = device_facts()
    log(f"received {len(want) - len(missing)} of {len(want)} files; device: {facts['gpu'] or 'no CUDA device'}")
    if not missing and check_imports:
        try:
            import afp.trainer  # noqa: F401  (the code a fine-tune runs imports here, with the carried wheels)
            from afp.plugins import get_adapter

            get_adapter(plan["config"]["policy"]["adapter"])
        except ImportError as e:
            raise HandoffError(f"the fine-tune cannot import {e.name or e} here; add its distribution to "
                               "afp.demo.gpu.DEVICE_MISSING and pack again") from e
        log("all loads are here and the trainer and its adapter import: ready to run")
    return {"missing": missing, "device": facts}


def device_facts() -> dict[str, Any]:
    import platform

    import torch

    cuda = torch.cuda.is_available()
    return {"gpu": torch.cuda.get_device_name(0) if cuda else None, "torch": torch.__version__,
            "cuda": torch.version.cuda, "python": platform.python_version(), "cpus": os.cpu_count()}


def project_seconds(logs: list[list[dict[str, Any]]], elapsed: float, steps: int) -> tuple[float, float]:
    """Seconds from the start until every run reaches ``steps``, from each run's last logged window (its
    ``wall_s`` is that window's time, over ``steps_in_window`` steps), and the slowest run's seconds per step."""
    per_step = max(rows[-1]["wall_s"] / max(1, rows[-1]["steps_in_window"]) for rows in logs)
    left = max(steps - rows[-1]["step"] for rows in logs)
    return elapsed + per_step * left, per_step


def run_device(gpu: Path, out: Path, *, device: str | None = None, started: float | None = None,
               log: Callable[[str], None] = print) -> dict[str, Any]:
    """Unpack, fine-tune every run of the plan at once, pack each run folder into parts and put the first run's
    parts into ``out``. ``device`` overrides the plan's (``cpu`` checks the hand-off on a machine without a GPU);
    ``started``: when the call began (``time.time()``), so the deadline leaves time to return the runs."""
    from afp.curves import read_jsonl

    plan = _device_plan(gpu)
    missing = receive(gpu, log=lambda m: None, check_imports=False)["missing"]
    if missing:
        raise HandoffError(f"{len(missing)} file(s) have not arrived ({missing[0]}, ...): send every load first, back to back")
    deadline = (started or time.time()) + CALL_LIMIT_S - RETURN_RESERVE_S
    inbox, work = gpu / "in", (gpu / "work").resolve()
    demo = work / "demo"
    shutil.rmtree(work, ignore_errors=True)
    demo.mkdir(parents=True)
    for a in plan["artifacts"]:
        joined = work / a["name"]
        _join([inbox / p for p in a["parts"]], joined, a["sha256"])
        _extract(joined, demo)
        joined.unlink()
    (demo / "demo_config.json").write_text(json.dumps(plan["config"], indent=2))
    steps, probe, budget = plan["config"]["policy"]["steps"], plan["probe_steps"], plan["budget_s"]
    procs: dict[str, subprocess.Popen] = {}
    outputs = []
    t0 = time.perf_counter()

    def stop_all() -> None:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    try:
        for r in plan["runs"]:
            cmd = [sys.executable, str(Path(__file__).resolve().parents[2] / "scripts" / "gpu_demo.py"), "run-one",
                   str(demo), r["name"], *(["--device", device] if device else [])]
            outputs.append((work / f"{r['name']}.out").open("w"))
            procs[r["name"]] = subprocess.Popen(cmd, stdout=outputs[-1], stderr=subprocess.STDOUT)
        checked = False
        while any(p.poll() is None for p in procs.values()):
            time.sleep(1)
            failed = [n for n, p in procs.items() if p.poll() not in (None, 0)]
            if failed:
                break
            if time.time() > deadline:
                raise HandoffError(f"the fine-tunes were still running {CALL_LIMIT_S - RETURN_RESERVE_S} s into the call; "
                                   f"stopped so the call can return. Hand off a new demo (--out) with fewer --set policy.steps")
            if checked:
                continue  # the rate is checked once; after it only failures and the deadline are watched
            logs = [read_jsonl(demo / r["log"]) for r in plan["runs"]]
            if not all(rows and rows[-1]["step"] >= min(probe, steps) for rows in logs):
                continue
            checked = True
            elapsed = time.perf_counter() - t0
            projected, per_step = project_seconds(logs, elapsed, steps)
            step_now = min(rows[-1]["step"] for rows in logs)
            log(f"at step {step_now}: {1 / per_step:.1f} steps/s for the slowest of {len(procs)} parallel runs, "
                f"{elapsed:.0f} s so far; {steps} steps project to {projected:.0f} s of a {budget} s budget")
            if projected > budget:
                fit = max(100, int((budget - (elapsed - step_now * per_step)) / per_step * 0.9) // 100 * 100)
                raise HandoffError(
                    f"{steps} steps would take about {projected:.0f} s here, past the {budget} s budget (measured "
                    f"{1 / per_step:.1f} steps/s); hand off a new demo (another --out: policy.steps is part of its "
                    f"fingerprint, so its collects and masker run again) with --set policy.steps={fit}")
    finally:
        stop_all()
        for f in outputs:
            f.close()
    failed = [n for n, p in procs.items() if p.returncode != 0]
    if failed:
        tail = (work / f"{failed[0]}.out").read_text().strip().splitlines()[-3:]
        raise HandoffError(f"fine-tune {failed[0]} failed on the device: {' | '.join(tail)}")
    facts = device_facts()
    facts["parallel_runs"] = len(procs)
    ret = work / "return"
    for r in plan["runs"]:
        folder = ret / r["name"]
        folder.mkdir(parents=True)
        result = json.loads((demo / r["run"] / "stage_result.json").read_text())
        archive = folder / f"{r['name']}.tar"
        _tar(archive, {r["run"]: demo / r["run"]}, xz=False, exclude=("checkpoints", "stage_result.json"))
        manifest = {"name": r["name"], "title": r["title"], "fingerprint": plan["fingerprint"], "handoff": plan["handoff"],
                    "device_root": str(demo), "sha256": _sha256(archive), "result": result, "device": facts}
        total = archive.stat().st_size
        parts = _split(archive, RETURN_FILE_BYTES)
        if len(parts) + 1 > RETURN_CALL_FILES or total + MARGIN > CALL_BYTES:
            raise HandoffError(f"{r['name']}'s run folder needs {len(parts)} parts, more than one call brings back")
        manifest["parts"] = [p.name for p in parts]
        (folder / f"{r['name']}.json").write_text(json.dumps(manifest, indent=2))
    log(f"all {len(procs)} fine-tunes done in {time.perf_counter() - t0:.0f} s on {facts['gpu'] or 'cpu'}")
    return fetch(gpu, plan["runs"][0]["name"], out, log=log)


def run_one(demo: Path, name: str, device: str | None = None) -> None:
    """One fine-tune of the plan, in its own process (what :func:`run_device` starts for each). It saves no
    checkpoint before its end: the device forgets them with the machine, and they cost device time."""
    from afp.demo.config import DemoConfig
    from afp.demo.pipeline import DemoPaths, finetune_stage, finetune_stages

    cfg = DemoConfig.model_validate(json.loads((demo / "demo_config.json").read_text()))
    r = next(r for r in finetune_stages(cfg) if r["name"] == name)
    paths = DemoPaths(demo, tuple(cfg.diagnosis_settings()), tuple(dict.fromkeys(cfg.eval.settings)))
    sp = paths.for_seed(r["seed"]) if r["several"] else paths
    masks = paths.training_masks(cfg.masks)
    t0 = time.perf_counter()
    result = finetune_stage(cfg, sp, r["policy"], str(masks), seed=r["seed"], device=device, save_every=cfg.policy.steps)
    result["device_seconds"] = time.perf_counter() - t0
    (sp.runs[r["policy"]] / "stage_result.json").write_text(json.dumps(result, indent=2))


def fetch(gpu: Path, name: str, out: Path, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Copy run ``name``'s returned parts into ``out`` (one call's worth)."""
    folder = gpu / "work" / "return" / name
    if not folder.is_dir():
        raise HandoffError(f"no returned run {name!r} on this machine: it was given back, or `run` has not finished; "
                           "send the loads and run again")
    out.mkdir(parents=True, exist_ok=True)
    for f in sorted(folder.iterdir()):
        shutil.copy2(f, out / f.name)
    log(f"{name}: {len(list(folder.iterdir()))} files in {out}")
    return json.loads((folder / f"{name}.json").read_text())


# ---- back here ---------------------------------------------------------------------------------------------

def unpack(demo: Path, returned: list[Path], log: Callable[[str], None] = print) -> list[str]:
    """Put the returned run folders into ``demo`` and record their fine-tune stages; returns the stages recorded.
    Each run is checked whole (its manifest, every part, the archive's sha256) before anything is placed."""
    from afp.atomic import replacing_dir
    from afp.demo.pipeline import finetune_stages
    from afp.demo.stages import StageRunner

    cfg, done = _load_demo(demo)
    wanted = {r["name"]: r for r in finetune_stages(cfg)}
    try:
        handoff = json.loads((demo / HANDOFF).read_text())["handoff"]
    except (OSError, ValueError, KeyError) as e:
        raise HandoffError(f"{demo} was never packed ({HANDOFF} missing or damaged); run python scripts/gpu_demo.py pack {demo}") from e
    manifests = [m for folder in returned for m in sorted(Path(folder).glob("finetune_*.json"))]
    if not manifests:
        raise HandoffError(f"no returned fine-tune in {', '.join(map(str, returned))}: pass the files_at folders of the run and fetch calls")
    runner = StageRunner(demo, cfg.fingerprint(), len(wanted))
    recorded = []
    for mf in manifests:
        try:
            m = json.loads(mf.read_text())
            name = m["name"]
            if name not in wanted:
                raise HandoffError(f"{mf}: {name!r} is not a fine-tune stage of {demo}")
            if m["fingerprint"] != cfg.fingerprint() or m.get("handoff") != handoff:
                raise HandoffError(f"{mf} comes from another demo or another pack than {demo}'s last; unpack that "
                                   "pack's own returns, or pack and run again")
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise HandoffError(f"{mf} is not a returned run's manifest ({e}); fetch that call again") from e
        if name in done or name in recorded:
            log(f"{name}: recorded already, left as it is")
            continue
        run = wanted[name]["run"]
        archive, tmp = demo / f".{name}.returned.tar", demo / f".{name}.unpacking"
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            _join([mf.parent / p for p in m["parts"]], archive, m["sha256"])
            tmp.mkdir()
            _extract(archive, tmp)
            if not (tmp / run / "policy").is_dir():
                raise HandoffError(f"{name}: the returned archive holds no {run}/policy; fetch that call again")
            (demo / run).parent.mkdir(parents=True, exist_ok=True)
            with replacing_dir(demo / f".{name}.placing", demo / run) as place:
                (tmp / run).rename(place)
        except (tarfile.TarError, OSError) as e:
            raise HandoffError(f"{name}: the returned archive cannot be unpacked ({e}); fetch that call again") from e
        finally:
            archive.unlink(missing_ok=True)
            shutil.rmtree(tmp, ignore_errors=True)
        local = json.dumps(str(demo.resolve()))[1:-1]
        result = json.loads(json.dumps(m["result"]).replace(json.dumps(m["device_root"])[1:-1], local))
        result["device"] = m["device"]
        runner.adopt(name, m["title"], float(result.get("device_seconds", 0.0)), result, where="device")
        recorded.append(name)
        log(f"{name}: policy in {result['policy']} (trained on {m['device'].get('gpu') or 'cpu'})")
    still = [n for n in wanted if n not in done and n not in recorded]
    if still:
        log(f"still to fetch: {', '.join(still)}")
    return recorded

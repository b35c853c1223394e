"""Fault campaigns: SIGKILL a real ``afp`` command at random moments, then resume; the result must not change.

``--target`` picks the command (all run through the real CLI in a subprocess, on tiny inputs):

- ``finetune``: ``afp finetune`` (ACT, toy dataset, ``save_every=1``); resumed with ``--resume`` when a
  checkpoint exists, else rerun; compared: the final trainable weights, bit for bit.
- ``predict``: ``afp masks predict`` (a tiny trained masker, toy dataset, one store file per episode);
  resumed by rerunning the same command; compared: every store file (tensor bytes, safetensors metadata
  as a dict: its key order is a per-process hash order) and ``index.json``.
- ``collect``: ``afp sim collect`` (lift_cue, a few episodes); resumed by rerunning the same command;
  compared: every file of the dataset: parquet rows and schema metadata (not HF ``datasets``' random
  ``fingerprint``), the mask store, JSON (not the report's own ``reused_from_cache`` count).
- ``demo``: ``afp demo --quick``; resumed by rerunning the same command; compared: both policies' weights,
  the predicted masks, and every number of ``report.json`` except wall times, speeds and paths.
- ``demo-full``: the same for the full ``afp demo`` (use ``--chain`` to put several kills in one case).

One uninterrupted reference run, then ``--kills`` runs, each SIGKILLed at a uniformly random moment of the
reference's wall time; ``--aimed`` of them instead wait past that moment until a temporary file or folder
exists (a checkpoint, mask-store episode, cache entry, stage record or dataset being written) and die
then. ``--chain K`` kills each run up to K times (every resume is killed again at a new random moment of
the remaining time) before it may finish, so K kills cost about one run. Every case must end identical to
the reference with no temporary left. One JSON line per kill, the counts, ``--json`` writes all of it;
``--figure`` draws the kill moments on a timeline coloured by outcome from one or more such JSON files.

    python benchmarks/fault_campaign.py --target predict --kills 20 --json docs/fault_predict.json
    python benchmarks/fault_campaign.py --figure docs/fault_campaign.png docs/fault_*.json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
TINY_ACT = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4", "afp.lam=10", "log_every=1", "save_every=1"]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
            "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}


def _afp(*args: str) -> list[str]:
    return [sys.executable, "-m", "afp.cli.main", *args]


def is_temporary(name: str) -> bool:
    """Names afp's writers use while a write is in flight (atomic files, checkpoint folders, caches)."""
    return (name.endswith(".writing") or name.startswith(".tmp_step_") or bool(re.match(r"^\.tmp[A-Za-z0-9]{6}$", name))  # Rust tempfile's or name.startswith(".latest.") or name.endswith(".tmp.npz")
            or (name.startswith(".") and (name.endswith(".tmp") or ".tmp-" in name))
            or bool(re.match(r"^\.[^.].*\.[a-z0-9_]{8}$", name)))  # tempfile.mkdtemp(prefix=".<name>.")


def temporaries(root: Path) -> list[str]:
    """Relative paths of every in-flight temporary under ``root`` (not descending into them)."""
    found: list[str] = []
    stack = [root]
    while stack:
        d = stack.pop()
        try:
            entries = list(os.scandir(d))
        except (FileNotFoundError, NotADirectoryError, PermissionError):
            continue
        for e in entries:
            if is_temporary(e.name):
                found.append(os.path.relpath(e.path, root))
            elif e.is_dir(follow_symlinks=False):
                stack.append(Path(e.path))
    return sorted(found)


# -- comparisons ---------------------------------------------------------------------------------------
def _safetensors_view(path: Path) -> tuple[dict, dict[str, bytes]]:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        return dict(f.metadata() or {}), {k: f.get_tensor(k).numpy().tobytes() for k in sorted(f.keys())}


def _parquet_view(path: Path) -> tuple[object, str]:
    """(schema metadata without HF ``datasets``' per-process random ``fingerprint``, sha256 of the rows).

    Two uninterrupted runs write parquet files that differ only in that fingerprint."""
    import hashlib

    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items() if k != b"ARROW:schema"}
    if "huggingface" in meta:
        hf = json.loads(meta["huggingface"])
        hf.pop("fingerprint", None)
        meta["huggingface"] = hf
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema.remove_metadata()) as w:
        w.write_table(table.replace_schema_metadata(None))
    return meta, hashlib.sha256(sink.getvalue().to_pybytes()).hexdigest()


def tree_digest(root: Path, *, skip: Callable[[str], bool] = lambda rel: False,
                json_filter: Callable[[str, object], object] | None = None) -> dict[str, object]:
    """``{relative path: content}`` of every file: safetensors as (metadata dict, tensor bytes), JSON
    parsed (and passed through ``json_filter``), anything else as its sha256."""
    import hashlib

    out: dict[str, object] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if not p.is_file() or skip(rel):
            continue
        if p.suffix == ".safetensors":
            out[rel] = _safetensors_view(p)
        elif p.suffix == ".parquet":
            out[rel] = _parquet_view(p)
        elif p.suffix == ".json" and json_filter is not None:
            out[rel] = json_filter(rel, json.loads(p.read_text()))
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def first_difference(a: dict, b: dict) -> str | None:
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            return f"{k}: only in {'reference' if k in a else 'resumed'}"
        if a[k] != b[k]:
            return f"{k}: differs"
    return None


def _timing(key: str) -> bool:
    """Keys whose values are wall times or speeds (they differ between any two runs)."""
    k = key.lower()
    return any(w in k for w in ("second", "time", "wall", "speed", "per_s", "fps_measured", "elapsed", "duration"))


def _scrub(obj: object, out_dir: str, drop: set[str]) -> object:
    """Replace the run folder in strings, drop the keys in ``drop`` and those holding timings or speeds."""
    if isinstance(obj, dict):
        return {k: _scrub(v, out_dir, drop) for k, v in obj.items() if k not in drop and not _timing(str(k))}
    if isinstance(obj, list):
        return [_scrub(v, out_dir, drop) for v in obj]
    if isinstance(obj, str):
        return obj.replace(out_dir, "<out>")
    return obj


# -- targets -------------------------------------------------------------------------------------------
@dataclass
class Target:
    name: str
    work: Path

    def setup(self) -> None:
        """Build the shared inputs (dataset, masker) once."""

    def command(self, out: Path) -> list[str]:
        raise NotImplementedError

    def resume_command(self, out: Path) -> list[str]:
        return self.command(out)

    def watched(self, out: Path) -> list[Path]:
        """Folders where this command's temporaries appear."""
        return [out]

    def in_write(self, out: Path) -> list[str]:
        """What is being written right now: temporaries, and datasets begun but not finished."""
        found = [t for w in self.watched(out) for t in temporaries(w)]
        # `afp sim collect` writes the LeRobot dataset in place and its afp_sim.json last.
        for info in out.rglob("meta/info.json") if out.is_dir() else []:
            if not (info.parent.parent / "afp_sim.json").exists() and (info.parent.parent.parent / (info.parent.parent.name + ".partial")).exists():
                found.append(os.path.relpath(info.parent.parent, out) + "/ (dataset being written)")
        return found

    def result(self, out: Path) -> dict[str, object]:
        raise NotImplementedError

    def finished(self, out: Path) -> bool:
        raise NotImplementedError


class Finetune(Target):
    steps = 4

    def setup(self) -> None:
        from afp.toydata import ToySpec, build_toy_dataset

        self.dataset = build_toy_dataset(self.work / "toy", ToySpec(episodes=4, frames=12, size=64, seed=0, masks="both"))

    def command(self, out: Path) -> list[str]:
        return _afp("finetune", "--adapter", "act", "--dataset", str(self.dataset), "-o", str(out), "--steps",
                    str(self.steps), "--batch-size", "2", "--no-progress", *sum([["--set", s] for s in TINY_ACT], []))

    def resume_command(self, out: Path) -> list[str]:
        from afp.checkpoint import has_checkpoints

        return self.command(out) + (["--resume"] if has_checkpoints(out) else [])

    def result(self, out: Path) -> dict[str, object]:
        p = out / "checkpoints" / f"step_{self.steps:08d}" / "trainable.safetensors"
        return {"trainable": _safetensors_view(p)[1]} if p.exists() else {}

    def finished(self, out: Path) -> bool:
        return (out / "policy").is_dir()


class Predict(Target):
    def setup(self) -> None:
        from afp.masker.synthetic import write_lerobot

        self.dataset, self.masker = self.work / "ds", self.work / "masker"
        if (self.masker / "checkpoints").is_dir() and (self.dataset / "meta" / "info.json").exists():
            return  # reused from an earlier campaign in this --work folder
        labelled = write_lerobot(self.work / "labelled", episodes=2, n_frames=6, size=(40, 56), cameras=("top", "wrist"),
                                 masks="feature", seed=4)
        self.dataset = write_lerobot(self.work / "ds", episodes=8, n_frames=12, size=(48, 64), cameras=("top", "wrist"),
                                     masks="none", seed=7)
        self.masker = self.work / "masker"
        cmd = _afp("masker", "train", "--data", str(labelled), "--out", str(self.masker), "--preset", "small",
                   "--text-encoder", "hashing", "--max-steps", "2", "--batch-size", "2", "--no-progress",
                   "--set", "model.num_frames=3", "--set", "data.short_side=32", "--set", "data.val_fraction=0.5")
        subprocess.run(cmd, check=True, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def command(self, out: Path) -> list[str]:
        return _afp("masks", "predict", "--model", str(self.masker), "--dataset", str(self.dataset), "--out",
                    str(out / "store"), "--batch-size", "2", "--no-progress")

    def result(self, out: Path) -> dict[str, object]:
        store = out / "store"
        return tree_digest(store, skip=lambda rel: rel.endswith(".lock"), json_filter=lambda rel, v: v) if store.is_dir() else {}

    def finished(self, out: Path) -> bool:
        return (out / "store" / "episode_000007.safetensors").exists()


class Collect(Target):
    episodes = 2

    def command(self, out: Path) -> list[str]:
        return _afp("sim", "collect", "--task", "lift_cue", "--episodes", str(self.episodes), "--size", "48",
                    "--out", str(out / "data"))

    def result(self, out: Path) -> dict[str, object]:
        data = out / "data"

        def filt(rel: str, v: object) -> object:
            return _scrub(v, str(data), {"reused_from_cache"})

        return tree_digest(data, skip=lambda rel: rel.endswith(".lock"), json_filter=filt) if data.is_dir() else {}

    def finished(self, out: Path) -> bool:
        return (out / "data" / "afp_sim.json").exists() and not (out / "data.partial").exists()


class Demo(Target):
    DROP = {"machine", "stages"}  # the host, and each stage's wall time (timings go by name: _timing)

    def command(self, out: Path) -> list[str]:
        return _afp("demo", "--quick", "--out", str(out / "demo"))

    def result(self, out: Path) -> dict[str, object]:
        d = out / "demo"
        res: dict[str, object] = {}
        for p in ("direct", "afp"):
            pol = d / "finetune" / p / "policy"
            for f in sorted(pol.glob("*.safetensors")) if pol.is_dir() else []:
                res[f"{p}/{f.name}"] = _safetensors_view(f)[1]
        store = d / "masks_predicted"
        if store.is_dir():
            res["masks_predicted"] = tree_digest(store, skip=lambda rel: rel.endswith(".lock") or rel == "index.json")
        rep = d / "report.json"
        if rep.exists():
            res["report"] = _scrub(json.loads(rep.read_text()), str(d), self.DROP)
        return res

    def finished(self, out: Path) -> bool:
        return (out / "demo" / "report.json").exists()


class DemoFull(Demo):
    """The full ``afp demo`` (default preset): the same comparison as ``demo``, minutes instead of seconds per run."""

    def command(self, out: Path) -> list[str]:
        return _afp("demo", "--out", str(out / "demo"))


TARGETS: dict[str, type[Target]] = {"finetune": Finetune, "predict": Predict, "collect": Collect, "demo": Demo,
                                    "demo-full": DemoFull}


# -- launching -----------------------------------------------------------------------------------------
class Forked:
    """``afp.cli.main.main()`` run in a forked child of this (already importing) process, like a Popen.

    The child is an ordinary process running the real CLI code from ``main()`` on; what it skips is only
    the import of torch, LeRobot and afp (tens of seconds on a loaded 2-core box, writing nothing), which
    the parent did once. SIGKILL hits the child exactly as it would hit ``python -m afp.cli.main``.
    """

    def __init__(self, cmd: list[str], log: Path) -> None:
        args = cmd[cmd.index("afp.cli.main") + 1:]
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        sys.stdout.flush()
        sys.stderr.flush()
        self.pid = os.fork()
        if self.pid == 0:  # child
            code = 1
            try:
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                os.setpgid(0, 0)
                sys.argv = ["afp", *args]
                from afp.cli.main import main as afp_main

                afp_main()
                code = 0
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            except BaseException:  # noqa: BLE001 - report and exit like an uncaught exception would
                import traceback

                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        try:
            os.setpgid(self.pid, self.pid)  # also from this side: no kill may find the group not yet made
        except OSError:  # the child already did it (or has exited)
            pass
        os.close(fd)
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self) -> int:
        if self.returncode is None:
            self.returncode = os.waitstatus_to_exitcode(os.waitpid(self.pid, 0)[1])
        return self.returncode

    def kill(self) -> None:
        try:
            os.killpg(self.pid, signal.SIGKILL)  # the command and any worker processes it started
        except ProcessLookupError:
            pass


class Spawned(subprocess.Popen):
    def __init__(self, cmd: list[str], log: Path) -> None:
        with open(log, "ab") as fh:
            super().__init__(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env(), start_new_session=True)

    def kill(self) -> None:
        try:
            os.killpg(self.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


LAUNCH: type = Spawned


def preimport(target: str) -> None:
    """What ``--fork`` imports once in the parent (the modules each command loads)."""
    import importlib

    for mod in ["torch", "afp.cli.main", "afp.trainer", "afp.masker.predict", "afp.masker.train", "afp.sim.collect",
                "afp.sim.episode", "afp.demo.pipeline", "afp.diagnose.run", "afp.sim.evaluate",
                "lerobot.datasets.lerobot_dataset", "lerobot.policies.act.modeling_act"]:
        try:
            importlib.import_module(mod)
        except ImportError as e:
            print(f"preimport: {mod} not importable ({e})")


# -- the campaign --------------------------------------------------------------------------------------
def run_to_end(cmd: list[str], log: Path) -> int:
    return LAUNCH(cmd, log).wait()


def kill_once(target: Target, cmd: list[str], out: Path, at: float, aimed: bool, log: Path) -> dict:
    """Start ``cmd``, SIGKILL it at ``at`` seconds (aimed: at the first temporary seen after ``at``)."""
    proc = LAUNCH(cmd, log)
    start = time.perf_counter()
    temps: list[str] = []
    while proc.poll() is None:
        now = time.perf_counter() - start
        if now >= at:
            if not aimed:
                break
            temps = target.in_write(out)
            if temps:
                break
        time.sleep(0.002)
    t = time.perf_counter() - start
    finished = proc.poll() is not None
    if not finished:
        proc.kill()
    proc.wait()
    left = target.in_write(out)
    return {"kill_at_s": round(t, 3), "aimed": aimed, "finished_before_kill": finished, "rc": proc.returncode,
            "temporary_at_kill": temps or left}


def campaign(args: argparse.Namespace) -> dict:
    rnd = random.Random(args.seed)
    work = Path(args.work or tempfile.mkdtemp(prefix=f"afp_fault_{args.target}_"))
    work.mkdir(parents=True, exist_ok=True)
    target = TARGETS[args.target](args.target, work)
    t0 = time.perf_counter()
    target.setup()
    print(f"setup: {time.perf_counter() - t0:.1f} s", flush=True)
    ref = work / "reference"
    t0 = time.perf_counter()
    proc = LAUNCH(target.command(ref), work / "reference.log")
    first_write = None  # when the command first wrote anything (before that it only imports and loads)
    while proc.poll() is None:
        if first_write is None and ref.exists() and any(ref.iterdir()):
            first_write = time.perf_counter() - t0
        time.sleep(0.01)
    wall = time.perf_counter() - t0
    first_write = wall if first_write is None else first_write
    rc = proc.returncode
    assert rc == 0 and target.finished(ref), f"reference run failed (rc {rc}), see {work / 'reference.log'}"
    reference = target.result(ref)
    print(f"reference: {wall:.1f} s, first write at {first_write:.1f} s", flush=True)

    kills: list[dict] = []
    cases: list[dict] = []
    deadline = time.perf_counter() + args.budget_s if args.budget_s else None
    i = 0
    while len(kills) < args.kills and (deadline is None or time.perf_counter() < deadline):
        out = work / f"case{i:02d}"
        log = work / f"case{i:02d}.log"
        events: list[dict] = []
        elapsed = 0.0  # command time spent so far on this case (across kills)
        cmd = target.command(out)
        for _k in range(args.chain):
            if len(kills) >= args.kills:
                break
            aimed = rnd.random() < args.aimed
            # Uniform over the reference's wall time, from this invocation's start (a resume is killed again).
            # (--from-first-write: from the moment the reference first wrote, skipping the import phase.)
            lo = first_write if args.from_first_write else 0.0
            ev = kill_once(target, cmd, out, rnd.uniform(lo, 0.95 * wall), aimed, log)
            ev["case"], ev["at_case_s"] = i, round(elapsed + ev["kill_at_s"], 3)
            elapsed += ev["kill_at_s"]
            events.append(ev)
            cmd = target.resume_command(out)
            if ev["finished_before_kill"]:
                break
            kills.append(ev)
        rc = 0
        if not (events and events[-1]["finished_before_kill"] and events[-1]["rc"] == 0):
            rc = run_to_end(target.resume_command(out), log)
        done = rc == 0 and target.finished(out)
        try:
            diff = first_difference(reference, target.result(out)) if done else f"resume failed (rc {rc})"
        except Exception as e:  # noqa: BLE001 - an unreadable result is an outcome, not a crash of the campaign
            diff = f"result unreadable: {e.__class__.__name__}: {e}"
        left = [t for w in target.watched(out) for t in temporaries(w)]
        case = {"case": i, "kills": sum(not e["finished_before_kill"] for e in events), "rc": rc, "identical": diff is None,
                "difference": diff, "temporaries_at_end": left, "log": str(log)}
        for e in events:
            e["identical"] = diff is None
        cases.append(case)
        for e in events:
            print(json.dumps(e), flush=True)
        print(json.dumps(case), flush=True)
        i += 1
    real = [k for k in kills if not k["finished_before_kill"]]
    summary = {
        "target": args.target, "seed": args.seed, "chain": args.chain, "reference_wall_s": round(wall, 2),
        "reference_first_write_s": round(first_write, 2), "from_first_write": args.from_first_write,
        "kills": len(real), "cases": len(cases), "aimed": sum(k["aimed"] for k in real),
        "with_temporary_at_kill": sum(bool(k["temporary_at_kill"]) for k in real),
        "identical_cases": sum(c["identical"] for c in cases),
        "kills_in_identical_cases": sum(k["identical"] for k in real),
        "temporaries_at_end": sum(bool(c["temporaries_at_end"]) for c in cases),
        "campaign_wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary), flush=True)
    result = {"summary": summary, "kills": kills, "cases": cases}
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


def load_run(path: Path) -> dict:
    """A campaign's ``--json`` file, or its printed output (one JSON line per kill and per case) when the
    campaign was stopped before it could write the file; the counts are then recomputed from the lines."""
    text = path.read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        pass
    kills, cases, wall, target = [], [], None, path.stem
    for line in text.splitlines():
        if line.startswith("reference:"):
            wall = float(line.split()[1])
        if not line.startswith("{"):
            continue
        row = json.loads(line)
        if "kill_at_s" in row and not row["finished_before_kill"]:
            kills.append(row)
        elif "difference" in row:
            cases.append(row)
        elif "target" in row:
            return {"summary": row, "kills": kills, "cases": cases}
    done = {c["case"] for c in cases}
    kills = [k for k in kills if k["case"] in done]  # a case cut off before its resume has no outcome
    summary = {"target": target, "reference_wall_s": wall, "kills": len(kills), "cases": len(cases),
               "aimed": sum(k["aimed"] for k in kills), "with_temporary_at_kill": sum(bool(k["temporary_at_kill"]) for k in kills),
               "identical_cases": sum(c["identical"] for c in cases), "kills_in_identical_cases": sum(k["identical"] for k in kills),
               "temporaries_at_end": sum(bool(c["temporaries_at_end"]) for c in cases), "stopped_early": True}
    return {"summary": summary, "kills": kills, "cases": cases}


def figure(path: Path, files: list[Path]) -> None:
    """One row per campaign: each kill at its moment as a fraction of the reference run, coloured by outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [load_run(f) for f in files]
    fig, ax = plt.subplots(figsize=(9, 1.6 + 0.75 * len(runs)))
    styles = {(True, False): ("#2a9d8f", "o", "identical; nothing being written at the kill"),
              (True, True): ("#264653", "D", "identical; a temporary or dataset being written at the kill"),
              (False, False): ("#e63946", "X", "NOT identical"), (False, True): ("#e63946", "X", "NOT identical")}
    seen: set[str] = set()
    labels = []
    for row, run in enumerate(runs):
        s = run["summary"]
        wall = s["reference_wall_s"]
        jit = random.Random(row)
        for k in run["kills"]:
            color, marker, label = styles[(k["identical"], bool(k["temporary_at_kill"]))]
            ax.scatter(k["kill_at_s"] / wall, row + jit.uniform(-0.18, 0.18), c=color, marker=marker, s=36,
                       label=None if label in seen else label, edgecolors="none")
            seen.add(label)
        labels.append(f"{s.get('label', s['target'])}\n{s['kills_in_identical_cases']}/{s['kills']} identical")
    ax.set_yticks(range(len(runs)), labels)
    ax.set_ylim(-0.6, len(runs) - 0.4)
    ax.set_xlabel("kill moment: seconds into that invocation / the uninterrupted run's wall time")
    ax.set_title("SIGKILL then resume: final result vs the uninterrupted run")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.legend(loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--target", choices=sorted(TARGETS), default="finetune")
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--aimed", type=float, default=0.5, help="fraction of kills that wait for a temporary to exist")
    ap.add_argument("--chain", type=int, default=1, help="kills per run before it may finish (each resume killed again)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--from-first-write", action="store_true",
                    help="draw kill moments from when the reference first wrote to its output, not from its start")
    ap.add_argument("--budget-s", type=float, default=None, help="stop starting new cases after this many seconds")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a new temporary folder)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--fork", action="store_true",
                    help="run each command in a forked child of this process (imports done once; see Forked)")
    ap.add_argument("--figure", type=Path, help="draw the figure from the JSON files given as arguments; run nothing")
    ap.add_argument("files", nargs="*", type=Path)
    args = ap.parse_args()
    if args.figure:
        figure(args.figure, args.files)
        return
    if args.fork:
        global LAUNCH
        os.environ.update({k: v for k, v in _env().items() if k != "PYTHONPATH"})
        preimport(args.target)
        LAUNCH = Forked
    campaign(args)


if __name__ == "__main__":
    main()

"""``afp sim collect``: scripted demonstrations as a LeRobot v3 dataset plus a ground-truth mask store.

Pipeline per episode seed: build the seed's scene, run the expert with cameras off (recording states),
and only if it succeeded replay the states to render RGB and relevance masks. Failed seeds are counted,
not kept. Seeds are tried in order ``seed, seed+1, ...`` and the first ``episodes`` successes are kept,
so the dataset does not depend on how many workers ran.

Resumable: every attempted seed leaves a file in ``<out>.partial/`` (the rendered episode, or a small
failure marker), written atomically and fsynced (temporary file, fsync, rename, folder fsync), so a kill
or power loss leaves whole files or none; temporaries of a killed run are removed when the next starts,
and a cached episode that cannot be read back is simulated again. Re-running the same command reuses the
cache and only simulates the seeds still missing; the LeRobot dataset and its mask store
(``<out>/afp_masks``) are then written into ``.<out>.writing/``, fsynced and renamed onto ``<out>`` in one
step (an old dataset replaced with ``--overwrite`` stays until then), and the cache is removed.

Image storage: dtype ``"image"`` (lossless PNG inside the parquet files), not ``"video"``. At 128 px a
frame is ~20 kB, demonstrations stay small, no video encoder is needed, and masks line up with frames
bit-exactly (no codec blur at object edges, which matters for a mask-alignment loss).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from afp.atomic import atomic_write_text, atomic_write_with, fsync_dir, fsync_tree, remove_stale_temps, storage_errors
from afp.constants import MASK_STORE_DIRNAME, image_feature_key
from afp.errors import UserError
from afp.sim.scene import check_setting
from afp.sim.tasks import CONTROL_FREQ, TaskSpec, get_task

CACHE_VERSION = 2  # 2: part masks (objects, robot, cue, distractors) beside the relevance mask
#: What a killed run leaves in the partial cache: the atomic writer's temporaries (and older ``*.tmp.npz``).
CACHE_STALE_PREFIXES = (".seed_", ".config.json.")


class CollectError(UserError, RuntimeError):
    """A user-facing problem with a collect request (bad output folder, mismatched cache, ...)."""


@dataclass(frozen=True)
class CollectConfig:
    task: str
    episodes: int
    setting: str
    cameras: tuple[str, ...]
    size: int
    seed: int = 0
    max_attempts: int | None = None  # default: 3 x episodes + 10
    parts: tuple[str, ...] = ()  # mask parts to store too (afp.sim.tasks.part_prefixes names; "all": every one)

    def attempts(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 3 * self.episodes + 10

    def cache_key(self) -> dict:
        return {"version": CACHE_VERSION, "task": self.task, "setting": self.setting, "cameras": list(self.cameras), "size": self.size,
                "parts": list(self.parts)}


@dataclass
class CollectReport:
    out: str
    task: str
    setting: str
    episodes: int
    frames: int
    failures: int
    attempted_seeds: list[int]
    kept_seeds: list[int]
    failed_seeds: list[int]
    reused_from_cache: int
    cameras: list[str]
    size: int
    instruction: str
    extra: dict = field(default_factory=dict)


def features_for(cameras: Sequence[str], size: int) -> dict:
    from afp.sim.episode import ACTION_NAMES, STATE_NAMES

    feats = {
        image_feature_key(c): {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
        for c in cameras
    }
    feats["observation.state"] = {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)}
    feats["action"] = {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)}
    return feats


# -- worker side ---------------------------------------------------------------------------------------
_WORKER_ENV: dict[str, object] = {}


def _cache_paths(cache: Path, seed: int) -> tuple[Path, Path]:
    return cache / f"seed_{seed:07d}.npz", cache / f"seed_{seed:07d}.fail.json"


def _cached_episode_ok(path: Path, cameras: Sequence[str]) -> bool:
    """A cached episode reads back whole (every member's CRC checks) with every array the dataset needs."""
    want = {"robot_states.npy", "actions.npy"} | {f"{k}__{c}.npy" for c in cameras for k in ("rgb", "mask")}
    try:
        with zipfile.ZipFile(path) as z:
            return want <= set(z.namelist()) and z.testzip() is None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        return False


def write_cached_episode(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """One seed's arrays as a compressed ``.npz``, written atomically and fsynced."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a temporary's name
            np.savez_compressed(f, **arrays)

    atomic_write_with(path, write)


def attempt_seed(cache: str, config: CollectConfig, seed: int) -> tuple[int, bool, bool]:
    """Simulate (and on success render) one seed into the cache. Returns (seed, success, reused)."""
    cache_dir = Path(cache)
    ok_path, fail_path = _cache_paths(cache_dir, seed)
    if ok_path.exists():
        if _cached_episode_ok(ok_path, config.cameras):
            return seed, True, True
        ok_path.unlink()  # damaged (e.g. written by an older afp without fsync before a power loss): redo it
    if fail_path.exists():
        return seed, False, True
    from afp.sim.episode import make_env, replay_frames, run_expert

    task = get_task(config.task)
    env = _WORKER_ENV.get(task.name)
    if env is None:
        env = _WORKER_ENV[task.name] = make_env(task)
    rec = run_expert(env, task, seed, config.setting)
    if not rec.success:
        atomic_write_text(fail_path, json.dumps({"seed": seed, "steps": len(rec.actions),
                                                 "last_phase": rec.phases[-1] if rec.phases else None}))
        return seed, False, False
    parts: dict = {}
    rgb, masks = replay_frames(env, rec, config.cameras, config.size, masks=True, parts=_wanted_parts(task, config.parts),
                               part_masks=parts)
    arrays = {"robot_states": rec.robot_states, "actions": rec.actions}
    for c in config.cameras:
        arrays[f"rgb__{c}"] = rgb[c]
        arrays[f"mask__{c}"] = masks[c].astype(np.float16)
        for k, per in parts.items():
            arrays[f"part__{k}__{c}"] = per[c].astype(np.float16)
    write_cached_episode(ok_path, arrays)
    return seed, True, False


def _wanted_parts(task: TaskSpec, names: Sequence[str]) -> dict[str, tuple[str, ...]]:
    from afp.sim.tasks import part_prefixes

    known = part_prefixes(task)
    if "all" in names:
        return known
    unknown = [n for n in names if n not in known]
    if unknown:
        raise CollectError(f"unknown mask part(s) {unknown} for task {task.name}; known: {sorted(known)} or 'all'")
    return {n: known[n] for n in names}


def _attempt_star(args) -> tuple[int, bool, bool]:
    return attempt_seed(*args)


# -- main side -----------------------------------------------------------------------------------------
def _prepare_cache(out: Path, config: CollectConfig) -> Path:
    cache = partial_cache_dir(out)
    key_path = cache / "config.json"
    if key_path.exists():
        try:
            known = json.loads(key_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            known = None
        if known != config.cache_key():
            what = f"a partial collection for {known}" if known is not None else "an unreadable config.json"
            raise CollectError(f"{cache} holds {what}, not {config.cache_key()}; delete it or choose another --out")
    with storage_errors(cache, "write the partial cache"):
        cache.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(cache, CACHE_STALE_PREFIXES)
        for old in cache.glob("*.tmp.npz"):  # the temporaries of afp versions before the atomic writer
            old.unlink(missing_ok=True)
        if not key_path.exists():
            atomic_write_text(key_path, json.dumps(config.cache_key(), indent=2))
    return cache


def _run_key(config: CollectConfig) -> dict:
    """What decides a collection's dataset (recorded in its ``afp_sim.json``)."""
    return {**config.cache_key(), "seed": config.seed, "episodes": config.episodes, "max_attempts": config.max_attempts}


def _finished_before_cleanup(out: Path, config: CollectConfig) -> CollectReport | None:
    """The report of a finished dataset of exactly this collection whose partial cache is still there (its run
    was killed between the rename and the cache's removal), else None."""
    record, cache = out / "afp_sim.json", partial_cache_dir(out)
    if not (out.is_dir() and record.is_file() and (cache / "config.json").is_file()):
        return None
    try:
        data = json.loads(record.read_text())
        report = CollectReport(**data)
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError):
        return None
    return report if report.extra.get("collect") == _run_key(config) else None


def partial_cache_dir(out: Path) -> Path:
    """``<out>.partial``: the per-seed cache of a collection into ``out``."""
    return out.with_name(out.name + ".partial")


def _writing_dir(out: Path) -> Path:
    """Where the dataset is assembled before one rename moves it onto ``out``."""
    return out.with_name(f".{out.name}.writing")


def _iterate_attempts(cache: Path, config: CollectConfig, workers: int) -> Iterator[tuple[int, bool, bool]]:
    seeds = [config.seed + k for k in range(config.attempts())]
    jobs = ((str(cache), config, s) for s in seeds)
    if workers <= 1:
        for job in jobs:
            yield _attempt_star(job)
        return
    ctx = mp.get_context("spawn")  # a fresh process per worker: no inherited GL or MuJoCo state
    with ctx.Pool(workers) as pool:
        yield from pool.imap(_attempt_star, jobs, chunksize=1)
        pool.terminate()


def collect(
    config: CollectConfig,
    out: str | Path,
    *,
    workers: int = 1,
    repo_id: str | None = None,
    overwrite: bool = False,
    keep_cache: bool = False,
    on_attempt: Callable[[int, bool, int, int], None] | None = None,
) -> CollectReport:
    """Collect ``config.episodes`` successful demonstrations into a LeRobot dataset at ``out``."""
    setting = check_setting(config.setting)
    task = get_task(config.task)
    if config.episodes < 1:
        raise CollectError(f"--episodes must be >= 1, got {config.episodes}")
    if config.size < 16 or config.size > 1024:
        raise CollectError(f"--size must be in 16..1024 pixels, got {config.size}")
    if not config.cameras:
        raise CollectError("--cameras is empty")
    unknown = [c for c in config.cameras if c not in _known_cameras(task)]
    if unknown:
        raise CollectError(f"unknown camera(s) {unknown} for task {task.name}; known: {list(_known_cameras(task))}")
    _wanted_parts(task, config.parts)  # unknown part names fail before simulating
    config = CollectConfig(task.name, config.episodes, setting, tuple(config.cameras), config.size, config.seed, config.max_attempts,
                           tuple(config.parts))
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CollectError(f"--out {out} is a file, not a folder; choose another --out")
    done = _finished_before_cleanup(out, config)
    if done is not None:  # a run killed after renaming its dataset into place, before removing its cache
        if not keep_cache:
            shutil.rmtree(partial_cache_dir(out), ignore_errors=True)
        return done
    if out.exists() and not overwrite:
        raise CollectError(f"{out} already exists; pass --overwrite to replace it (a cached partial run in {out.name}.partial is kept)")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise CollectError(f"cannot write {out}: {parent} is a file, not a folder; choose another --out")
            break
    from afp.extras import require_package

    require_package("lerobot", "lerobot")  # fail before simulating, not after
    cache = _prepare_cache(out, config)

    kept: list[int] = []
    failed: list[int] = []
    attempted: list[int] = []
    reused = 0
    for seed, ok, was_cached in _iterate_attempts(cache, config, workers):
        attempted.append(seed)
        reused += int(was_cached)
        (kept if ok else failed).append(seed)
        if on_attempt is not None:
            on_attempt(seed, ok, len(kept), len(failed))
        if len(kept) >= config.episodes:
            break
    if len(kept) < config.episodes:
        raise CollectError(
            f"only {len(kept)} of {config.episodes} episodes succeeded in {len(attempted)} attempts "
            f"(seeds {config.seed}..{config.seed + len(attempted) - 1}); the expert fails too often on {task.name} "
            f"({setting}). Raise --max-attempts; finished seeds stay cached in {cache}"
        )
    writing = _writing_dir(out)
    with storage_errors(writing, "write the dataset"):
        if writing.exists():
            shutil.rmtree(writing)  # left by a run killed while writing the dataset
        try:
            frames = _write_dataset(task, config, cache, kept, writing, repo_id or f"afp-sim/{task.name}_{setting}")
        except BaseException:
            shutil.rmtree(writing, ignore_errors=True)  # the cache stays: a rerun writes the dataset again
            raise
    report = CollectReport(
        out=str(out), task=task.name, setting=setting, episodes=len(kept), frames=frames, failures=len(failed),
        attempted_seeds=attempted, kept_seeds=kept, failed_seeds=failed, reused_from_cache=reused,
        cameras=list(config.cameras), size=config.size, instruction=task.instruction,
        extra={"collect": _run_key(config)},
    )  # fmt: skip
    with storage_errors(writing, "write the dataset"):
        try:
            (writing / "afp_sim.json").write_text(json.dumps(asdict(report), indent=2))
            fsync_tree(writing)
        except BaseException:
            shutil.rmtree(writing, ignore_errors=True)
            raise
        if out.exists():
            shutil.rmtree(out)  # --overwrite: the old dataset goes only now that the new one is complete
        os.replace(writing, out)
        fsync_dir(out.parent)
    if not keep_cache:
        shutil.rmtree(cache, ignore_errors=True)
    return report


def _known_cameras(task: TaskSpec) -> tuple[str, ...]:
    return tuple(dict.fromkeys(task.cameras + ("agentview", "robot0_eye_in_hand", "frontview", "birdview", "sideview")))


def _write_dataset(task: TaskSpec, config: CollectConfig, cache: Path, seeds: list[int], out: Path, repo_id: str) -> int:
    from afp.extras import require_package

    require_package("lerobot", "lerobot")
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from afp.mask_store import MaskStore

    datasets.disable_progress_bars()  # one "Map" bar per episode would drown afp's own progress bar
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=CONTROL_FREQ, features=features_for(config.cameras, config.size), root=out,
        robot_type="panda", use_videos=False, video_backend="pyav",  # pyav: no torchcodec/FFmpeg probe noise
    )  # fmt: skip
    frames = 0
    masks_per_episode: list[dict[str, np.ndarray]] = []
    parts_per_episode: list[dict[str, dict[str, np.ndarray]]] = []
    try:
        for seed in seeds:
            data = np.load(_cache_paths(cache, seed)[0])
            n = len(data["actions"])
            for t in range(n):
                frame = {image_feature_key(c): data[f"rgb__{c}"][t] for c in config.cameras}
                frame["observation.state"] = data["robot_states"][t].astype(np.float32)
                frame["action"] = data["actions"][t].astype(np.float32)
                frame["task"] = task.instruction
                ds.add_frame(frame)
            ds.save_episode()
            masks_per_episode.append({c: data[f"mask__{c}"] for c in config.cameras})
            parts_per_episode.append({k.split("__")[1]: {} for k in data.files if k.startswith("part__")})
            for k in data.files:
                if k.startswith("part__"):
                    _, part, cam = k.split("__", 2)
                    parts_per_episode[-1][part][cam] = data[k]
            frames += n
    finally:
        ds.finalize()
    images = out / "images"  # LeRobot's scratch folder for PNGs; empty once the episodes are saved
    if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
        shutil.rmtree(images)
    store = MaskStore(out / MASK_STORE_DIRNAME, create=True)
    import torch

    for ep, masks in enumerate(masks_per_episode):
        store.write_episode(ep, {c: torch.from_numpy(m.astype(np.float32)) for c, m in masks.items()})
    store.set_meta(
        source="afp sim ground truth", task=task.name, setting=config.setting, episode_seeds=seeds,
        relevant=list(task.mask_prefixes), soft_edges="gaussian blur, sigma = size/128 px",
    )  # fmt: skip
    _write_part_stores(task, config, out, seeds, parts_per_episode)
    return frames


def _write_part_stores(task: TaskSpec, config: CollectConfig, out: Path, seeds: list[int],
                       parts_per_episode: list[dict[str, dict[str, np.ndarray]]]) -> None:
    """One mask store per part under ``<out>/afp_mask_parts/<part>`` (what the behavioural measures read)."""
    import torch

    from afp.mask_store import MaskStore
    from afp.sim.tasks import PARTS_DIRNAME, part_prefixes

    prefixes = part_prefixes(task)
    for part in sorted({p for per in parts_per_episode for p in per}):
        store = MaskStore(out / PARTS_DIRNAME / part, create=True)
        for ep, per in enumerate(parts_per_episode):
            store.write_episode(ep, {c: torch.from_numpy(m.astype(np.float32)) for c, m in per[part].items()})
        store.set_meta(source="afp sim ground truth", part=part, prefixes=list(prefixes.get(part, ())), task=task.name,
                       setting=config.setting, episode_seeds=seeds)

"""``afp sim eval``: closed-loop rollouts of a saved LeRobot policy in the ID or OOD scenes.

The policy runs exactly as a user would deploy it: loaded with LeRobot's own ``from_pretrained`` and
its saved pre/post-processors, fed raw camera frames and the robot state through LeRobot's
``predict_action``. Nothing from afp touches the policy at inference (AFP only changes training).
Episode ``i`` uses scene seed ``seed + i``, so any two policies evaluated with the same ``--seed`` face
the same layouts and the same distractors; torch, numpy and ``random`` are seeded with it too for the
episode, so a stochastic policy's rollout depends on its seed alone. That is what lets
:func:`evaluate_policy` with ``workers=N`` run episodes in N processes and still give the serial run's
per-episode results (bit for bit when the serial run also uses one torch thread).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import random
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

import numpy as np

from afp.constants import IMAGE_PREFIX
from afp.diagnose.stats import wilson_interval
from afp.errors import UserError
from afp.sim.scene import check_setting
from afp.sim.tasks import get_task

T = TypeVar("T")


class EvalError(UserError, RuntimeError):
    """A user-facing problem with an evaluation request."""


@dataclass
class LoadedPolicy:
    policy: Any
    preprocessor: Any
    postprocessor: Any
    config: Any
    device: Any
    overrides: dict[str, Any] = field(default_factory=dict)  # the inference fields changed at load

    @property
    def cameras(self) -> list[str]:
        return [k[len(IMAGE_PREFIX) :] for k in self.config.input_features if k.startswith(IMAGE_PREFIX)]

    @property
    def image_size(self) -> tuple[int, int]:
        shapes = {tuple(f.shape[-2:]) for k, f in self.config.input_features.items() if k.startswith(IMAGE_PREFIX)}
        if len(shapes) != 1:
            raise EvalError(f"the policy's cameras have different sizes {sorted(shapes)}; afp sim renders one size")
        return shapes.pop()


#: Config fields a rollout may change on a saved policy: how it executes its action chunks, not its weights
#: (LeRobot's ACT reads both only when acting; ``lerobot-eval`` sets them the same way).
INFERENCE_FIELDS = ("n_action_steps", "temporal_ensemble_coeff")


def load_policy_for_eval(policy_dir: str | Path, device: str = "cpu", overrides: dict[str, Any] | None = None) -> LoadedPolicy:
    """Load a policy saved by LeRobot (``save_pretrained``) with its own processors, ready for rollouts.

    ``overrides``: inference-only config fields (:data:`INFERENCE_FIELDS`), e.g. ``{"n_action_steps": 1}`` to
    re-plan every step instead of executing whole chunks."""
    path = Path(policy_dir)
    if not (path / "config.json").exists():
        raise EvalError(f"{path} is not a saved LeRobot policy (no config.json); pass the folder save_pretrained wrote")
    overrides = check_inference_overrides(overrides)
    cfg = _saved_config(path)  # checks that LeRobot is installed first (an install hint, not an ImportError)
    import torch
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg.device = device
    _apply_inference_overrides(cfg, overrides, path)  # outside the try below: its errors name the override
    try:
        policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    except Exception as e:  # noqa: BLE001 - LeRobot/draccus/safetensors raise many types for a damaged save
        raise _damaged_save(path, e) from e
    policy.to(device).eval()
    try:
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}})
    except FileNotFoundError as e:
        raise EvalError(f"{path} has no saved pre/post-processors (policy_preprocessor.json): {e}") from e
    return LoadedPolicy(policy, pre, post, cfg, torch.device(device), overrides)


def check_inference_overrides(overrides: dict[str, Any] | None) -> dict[str, Any]:
    """``overrides`` as a dict, refused (before any worker starts) when it names a field a rollout may not change."""
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - set(INFERENCE_FIELDS))
    if bad:
        raise EvalError(f"a rollout can change only the inference fields {', '.join(INFERENCE_FIELDS)} of a saved policy, "
                        f"not {', '.join(bad)}; fine-tune again to change the others")
    _check_chunk_execution(overrides.get("n_action_steps"), overrides.get("temporal_ensemble_coeff"))
    return overrides


def _check_chunk_execution(steps: Any, coeff: Any, chunk: int | None = None) -> None:
    """How a policy executes its chunks must make sense: ``1 <= n_action_steps (<= chunk_size)``, and
    ensembling only when re-planning every step. The overrides alone, then merged into a saved config."""
    if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool) or steps < 1):
        raise EvalError(f"n_action_steps must be a whole number >= 1, got {steps!r}")
    if steps is not None and chunk is not None and steps > int(chunk):
        raise EvalError(f"n_action_steps={steps} must be between 1 and the policy's chunk_size {chunk}")
    if coeff is not None and steps != 1:
        raise EvalError("temporal_ensemble_coeff needs n_action_steps=1 (ensembling re-plans every step); set both")


def _damaged_save(path: Path, e: Exception) -> EvalError:
    brief = " ".join(str(e).split())[:300]
    return EvalError(f"could not load the policy in {path} ({type(e).__name__}: {brief}); its config.json or "
                     "weights are damaged or from another LeRobot version: save the policy again")


def _saved_config(path: Path) -> Any:
    """The saved policy's config alone (no weights), with the errors :func:`load_policy_for_eval` gives."""
    from afp.extras import require_package

    require_package("lerobot", "lerobot")
    import lerobot.policies.factory  # noqa: F401 - registers the policy types a saved config names
    from lerobot.configs.policies import PreTrainedConfig

    try:
        return PreTrainedConfig.from_pretrained(str(path))
    except Exception as e:  # noqa: BLE001 - draccus/json raise many types for a damaged config
        raise _damaged_save(path, e) from e


def _apply_inference_overrides(cfg: Any, overrides: dict[str, Any], path: Path) -> None:
    """Set ``overrides`` on a loaded config, with the checks LeRobot's ACT makes when a config is built."""
    for key, value in overrides.items():
        if not hasattr(cfg, key):
            raise EvalError(f"the {cfg.type} policy in {path} has no {key!r} field; drop that rollout override")
        setattr(cfg, key, value)
    _check_chunk_execution(getattr(cfg, "n_action_steps", None), getattr(cfg, "temporal_ensemble_coeff", None),
                           getattr(cfg, "chunk_size", None))


#: ``--adapter lerobot``: any checkpoint in LeRobot's format, whichever policy wrote it (the CLI's default).
LEROBOT_FORMAT = "lerobot"


def checkpoint_format(name: str) -> str:
    """The checkpoint format the adapter registered as ``name`` declares (``AdapterInfo.checkpoint_format``)."""
    from afp.plugins import get_adapter
    from afp.protocol import adapter_info

    return adapter_info(get_adapter(name)).checkpoint_format


def lerobot_adapters() -> list[str]:
    """Registered adapters whose checkpoints are LeRobot policies (adapters unusable here are left out)."""
    from afp.plugins import list_adapters

    out = []
    for name in list_adapters():
        try:
            if checkpoint_format(name) == LEROBOT_FORMAT:
                out.append(name)
        except Exception:  # noqa: BLE001 - a missing extra or a broken plugin: it cannot be evaluated here anyway
            continue
    return out


def loader_for_adapter(name: str) -> Callable[..., LoadedPolicy]:
    """How ``afp sim eval`` loads a checkpoint of adapter ``name``: read from its declared checkpoint format,
    never from a list of names, so a third-party adapter with LeRobot checkpoints is evaluated the same way."""
    from afp.plugins import AdapterUnavailableError, UnknownAdapterError

    key = name.strip()
    if key.lower() == LEROBOT_FORMAT:
        return load_policy_for_eval
    try:
        fmt = checkpoint_format(key)
    except (UnknownAdapterError, AdapterUnavailableError) as e:
        problem = str(e)
    except (TypeError, ValueError) as e:  # pydantic's ValidationError is a ValueError
        first = str(e).splitlines()[:3]
        problem = f"adapter {key!r} does not describe itself with a valid AdapterInfo ({' '.join(first)})"
    else:
        if fmt == LEROBOT_FORMAT:
            return load_policy_for_eval
        problem = f"adapter {key!r} saves {fmt!r} checkpoints, and afp sim eval loads LeRobot checkpoints only"
    raise EvalError(f"{problem}; adapters with LeRobot checkpoints: {', '.join(lerobot_adapters()) or '(none installed)'} "
                    f"(or --adapter {LEROBOT_FORMAT} for any LeRobot checkpoint)")


@dataclass
class RolloutResult:
    episode: int
    seed: int
    success: bool
    steps: int
    distractors: list[str]
    strip: str | None = None


@dataclass
class EvalReport:
    task: str
    setting: str
    policy: str
    adapter: str
    episodes: int
    successes: int
    success_rate: float
    wilson95: tuple[float, float]
    seed: int
    cameras: list[str]
    image_size: list[int]
    seconds: float
    rollouts: list[RolloutResult] = field(default_factory=list)
    workers: int = 1
    overrides: dict[str, Any] = field(default_factory=dict)  # inference fields changed on the saved policy


def _strip_png(frames: list[np.ndarray], path: Path, success: bool) -> None:
    from PIL import Image

    row = np.concatenate(frames, axis=1)
    bar = np.zeros((4, row.shape[1], 3), np.uint8)
    bar[:] = (40, 180, 60) if success else (200, 40, 40)
    Image.fromarray(np.concatenate([row, bar], axis=0)).save(path)


def _check_request(loaded: LoadedPolicy, episodes: int) -> tuple[list[str], int, int]:
    """The policy's cameras and image size, refusing policies afp sim cannot feed."""
    if episodes < 1:
        raise EvalError(f"--episodes must be >= 1, got {episodes}")
    cameras = loaded.cameras
    if not cameras:
        raise EvalError("the policy takes no observation.images.* input; afp sim eval needs a vision policy")
    h, w = loaded.image_size
    if h != w:
        raise EvalError(f"afp sim renders square images; the policy expects {h}x{w}")
    if "observation.state" in loaded.config.input_features:
        dim = loaded.config.input_features["observation.state"].shape[0]
        if dim != 9:
            raise EvalError(f"the policy's observation.state has {dim} dims; afp sim provides 9 (eef pos, eef quat wxyz, 2 gripper joints)")
    return cameras, h, w


@contextmanager
def _episode_rng(seed: int) -> Iterator[None]:
    """Seed torch, numpy and ``random`` with the episode's scene seed, restoring the caller's state after.

    A stochastic policy (flow matching, diffusion) then draws the same noise in episode ``i`` whatever ran
    before it in the same process, so a rollout depends on its seed only: serial and parallel runs agree.
    """
    import torch

    np_state, py_state = np.random.get_state(), random.getstate()
    with torch.random.fork_rng(devices=list(range(torch.cuda.device_count())) if torch.cuda.is_initialized() else []):
        torch.manual_seed(seed)
        np.random.seed(seed % 2**32)
        random.seed(seed)
        try:
            yield
        finally:
            np.random.set_state(np_state)
            random.setstate(py_state)


class _Rollouts:
    """One simulator and renderer that roll a loaded policy out for any episode index, one at a time."""

    def __init__(self, loaded: LoadedPolicy, task_name: str, setting: str, episodes: int, seed: int, out: Path,
                 horizon: int | None, strip_frames: int) -> None:
        from afp.sim.episode import make_env

        self.setting = check_setting(setting)
        self.task = get_task(task_name)
        self.cameras, self.h, self.w = _check_request(loaded, episodes)
        self.loaded, self.seed, self.out, self.strip_frames = loaded, seed, Path(out), strip_frames
        self.out.mkdir(parents=True, exist_ok=True)
        self.steps_max = horizon or self.task.horizon
        self.env = make_env(self.task)
        self.renderer: Any = None
        self.model_id: int | None = None

    def run(self, i: int) -> RolloutResult:
        """Episode ``i``: scene seed ``seed + i``; its outcome depends on that seed alone."""
        from lerobot.common.control_utils import predict_action

        from afp.sim.episode import robot_state
        from afp.sim.render import SceneRenderer

        env, loaded, cameras, steps_max = self.env, self.loaded, self.cameras, self.steps_max
        ep_seed = self.seed + i
        env.afp_reset(ep_seed, self.setting)
        model = env.sim.model._model
        if self.renderer is None or self.model_id != id(model):
            if self.renderer is not None:
                self.renderer.close()
            self.renderer = SceneRenderer(model, self.w, self.h)
            self.model_id = id(model)
        renderer = self.renderer
        loaded.policy.reset()
        keep = set(np.linspace(0, steps_max - 1, self.strip_frames).astype(int).tolist())
        frames: list[np.ndarray] = []
        success, steps = False, 0
        with _episode_rng(ep_seed):
            for t in range(steps_max):
                obs = {f"{IMAGE_PREFIX}{c}": renderer.render(env.sim.data._data, c, segmentation=False).rgb for c in cameras}
                obs["observation.state"] = robot_state(env)
                if t in keep:
                    frames.append(obs[f"{IMAGE_PREFIX}{cameras[0]}"])
                action = predict_action(obs, loaded.policy, loaded.device, loaded.preprocessor, loaded.postprocessor,
                                        use_amp=False, task=self.task.instruction, robot_type="panda")
                a = np.clip(np.asarray(action.detach().cpu().numpy(), np.float64).reshape(-1)[:7], -1.0, 1.0)
                env.step(a)
                steps = t + 1
                if env._check_success():
                    success = True
                    break
        if len(frames) < self.strip_frames:
            frames.append(renderer.render(env.sim.data._data, cameras[0], segmentation=False).rgb)
        strip = self.out / f"rollout_{i:03d}_seed{ep_seed}.png"
        _strip_png(frames, strip, success)
        return RolloutResult(i, ep_seed, success, steps, env.afp_distractor_classes, strip.name)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.env.close()


def _report(loaded_cameras: list[str], size: tuple[int, int], task_name: str, setting: str, seed: int,
            results: list[RolloutResult], out: Path, policy_label: str, adapter: str, seconds: float,
            workers: int, overrides: dict[str, Any]) -> EvalReport:
    results = sorted(results, key=lambda r: r.episode)
    k = sum(r.success for r in results)
    lo, hi = wilson_interval(k, len(results))
    report = EvalReport(
        task=get_task(task_name).name, setting=check_setting(setting), policy=policy_label, adapter=adapter,
        episodes=len(results), successes=k, success_rate=k / len(results), wilson95=(lo, hi), seed=seed,
        cameras=loaded_cameras, image_size=list(size), seconds=seconds, rollouts=results, workers=workers,
        overrides=dict(overrides),
    )  # fmt: skip
    (Path(out) / "results.json").write_text(json.dumps(asdict(report), indent=2))
    return report


def evaluate(
    loaded: LoadedPolicy,
    task_name: str,
    setting: str,
    episodes: int,
    seed: int,
    out: str | Path,
    *,
    policy_label: str = "",
    adapter: str = "lerobot",
    horizon: int | None = None,
    strip_frames: int = 8,
    on_rollout: Callable[[RolloutResult], None] | None = None,
) -> EvalReport:
    """Roll out ``loaded`` for ``episodes`` seeded scenes in this process; write ``results.json`` and a PNG strip per rollout."""
    t0 = time.perf_counter()
    runner = _Rollouts(loaded, task_name, setting, episodes, seed, Path(out), horizon, strip_frames)
    results: list[RolloutResult] = []
    try:
        for i in range(episodes):
            r = runner.run(i)
            results.append(r)
            if on_rollout is not None:
                on_rollout(r)
    finally:
        runner.close()
    return _report(runner.cameras, (runner.h, runner.w), task_name, setting, seed, results, Path(out), policy_label,
                   adapter, time.perf_counter() - t0, 1, loaded.overrides)


# -- parallel rollouts -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _WorkerJob:
    """Everything a worker process needs to load the policy and the simulator itself (nothing live crosses)."""

    policy_dir: str
    adapter: str
    device: str
    task_name: str
    setting: str
    episodes: int
    seed: int
    out: str
    horizon: int | None
    strip_frames: int
    overrides: tuple[tuple[str, Any], ...] = ()


_WORKER_STATE: dict[str, Any] = {}


def _init_worker() -> None:
    """One torch thread per worker: N workers share the cores instead of oversubscribing them."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    import torch

    torch.set_num_threads(1)


def _close_worker() -> None:
    runner = _WORKER_STATE.pop("runner", None)
    if runner is not None:
        runner.close()


def _worker_rollout(job: _WorkerJob, i: int) -> tuple[RolloutResult, list[str], tuple[int, int]]:
    """Run episode ``i`` in a worker process, loading the policy and the env on the worker's first episode."""
    if _WORKER_STATE.get("job") != job:
        _close_worker()
        loaded = loader_for_adapter(job.adapter)(job.policy_dir, device=job.device, overrides=dict(job.overrides))
        _WORKER_STATE["runner"] = _Rollouts(loaded, job.task_name, job.setting, job.episodes, job.seed, Path(job.out),
                                            job.horizon, job.strip_frames)
        _WORKER_STATE["job"] = job
    runner: _Rollouts = _WORKER_STATE["runner"]
    return runner.run(i), runner.cameras, (runner.h, runner.w)


#: Imported once by the fork server, so N workers do not each spend seconds importing LeRobot.
_PRELOAD = ["afp.sim.evaluate", "lerobot.common.control_utils", "lerobot.policies.factory"]


def _worker_context() -> Any:
    """Workers fork from a fork server: a fresh interpreter that has only imported modules.

    Like ``spawn`` a worker inherits no GL context, MuJoCo model, CUDA state or busy torch thread pool
    from the caller (each builds its own simulator and EGL renderer), but the slow imports happen once
    per session in the server instead of once per worker. Where there is no fork server (Windows,
    macOS spawn-only builds) it is ``spawn``.
    """
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


def map_in_workers(fn: Callable[..., T], calls: list[tuple], workers: int,
                   on_result: Callable[[int, T], None] | None = None) -> list[T]:
    """``[fn(*args) for args in calls]`` in ``workers`` spawned processes, results in call order.

    Results arrive in any order (``on_result(k, result)`` sees each as it lands). A worker that raises
    stops the run with its own exception; a worker that dies (killed, segfault, out of memory) raises
    :class:`EvalError` naming the unfinished calls instead of hanging.
    """
    ctx = _worker_context()
    results: dict[int, T] = {}
    pool = ProcessPoolExecutor(max_workers=max(1, min(workers, len(calls))), mp_context=ctx, initializer=_init_worker)
    try:
        futures = {pool.submit(fn, *args): k for k, args in enumerate(calls)}
        for fut in as_completed(futures):
            k = futures[fut]
            try:
                results[k] = fut.result()
            except BrokenProcessPool as e:
                missing = sorted(set(range(len(calls))) - set(results))
                raise EvalError(f"a worker process died ({e}); unfinished: {len(missing)} of {len(calls)} "
                                f"(first {missing[:5]}); rerun with --workers 1 to see the failure in this process") from None
            if on_result is not None:
                on_result(k, results[k])
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)  # queued calls are dropped; running ones finish on their own
        raise
    pool.shutdown(wait=True)
    return [results[k] for k in range(len(calls))]


def evaluate_policy(
    policy_dir: str | Path,
    task_name: str,
    setting: str,
    episodes: int,
    seed: int,
    out: str | Path,
    *,
    adapter: str = "lerobot",
    device: str = "cpu",
    workers: int = 1,
    policy_label: str | None = None,
    horizon: int | None = None,
    strip_frames: int = 8,
    on_rollout: Callable[[RolloutResult], None] | None = None,
    overrides: dict[str, Any] | None = None,
) -> EvalReport:
    """Evaluate a saved policy; ``workers > 1`` runs the episodes in that many spawned processes.

    ``overrides``: inference-only fields of the saved config (see :func:`load_policy_for_eval`).

    Each worker loads the policy and builds its own simulator and offscreen renderer, with one torch
    thread. Episode ``i`` always uses scene seed ``seed + i`` and per-episode RNG seeding, so the
    per-episode results equal the serial run's whatever the order the workers finish in; the report
    lists the rollouts sorted by episode. ``workers == 1`` is :func:`evaluate` in this process.
    """
    if workers < 1:
        raise EvalError(f"--workers must be >= 1, got {workers}")
    if episodes < 1:
        raise EvalError(f"--episodes must be >= 1, got {episodes}")
    load = loader_for_adapter(adapter)
    label = str(policy_dir) if policy_label is None else policy_label
    if workers == 1:
        return evaluate(load(policy_dir, device=device, overrides=overrides), task_name, setting, episodes, seed, out, policy_label=label,
                        adapter=adapter, horizon=horizon, strip_frames=strip_frames, on_rollout=on_rollout)
    check_setting(setting)
    get_task(task_name)
    overrides = check_inference_overrides(overrides)
    if not (Path(policy_dir) / "config.json").exists():
        raise EvalError(f"{policy_dir} is not a saved LeRobot policy (no config.json); pass the folder save_pretrained wrote")
    if overrides:  # checked here on the saved config too, so a bad value stops before any worker starts
        _apply_inference_overrides(_saved_config(Path(policy_dir)), overrides, Path(policy_dir))
    Path(out).mkdir(parents=True, exist_ok=True)
    job = _WorkerJob(str(Path(policy_dir).resolve()), adapter, device, task_name, setting, episodes, seed,
                     str(Path(out).resolve()), horizon, strip_frames, tuple(sorted(overrides.items())))
    t0 = time.perf_counter()
    done = map_in_workers(_worker_rollout, [(job, i) for i in range(episodes)], workers,
                          on_result=(lambda k, res: on_rollout(res[0])) if on_rollout is not None else None)
    _, cameras, size = done[0]
    return _report(cameras, size, task_name, setting, seed, [d[0] for d in done], Path(out), label, adapter,
                   time.perf_counter() - t0, min(workers, episodes), overrides)

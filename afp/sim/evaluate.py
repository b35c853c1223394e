"""``afp sim eval``: closed-loop rollouts of a saved LeRobot policy in the ID or OOD scenes.

The policy runs exactly as a user would deploy it: loaded with LeRobot's own ``from_pretrained`` and
its saved pre/post-processors, fed raw camera frames and the robot state through LeRobot's
``predict_action``. Nothing from afp touches the policy at inference (AFP only changes training).
Episode ``i`` uses scene seed ``seed + i``, so any two policies evaluated with the same ``--seed`` face
the same layouts and the same distractors.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from afp.constants import IMAGE_PREFIX
from afp.diagnose.stats import wilson_interval
from afp.errors import UserError
from afp.sim.scene import check_setting
from afp.sim.tasks import get_task


class EvalError(UserError, RuntimeError):
    """A user-facing problem with an evaluation request."""


@dataclass
class LoadedPolicy:
    policy: Any
    preprocessor: Any
    postprocessor: Any
    config: Any
    device: Any

    @property
    def cameras(self) -> list[str]:
        return [k[len(IMAGE_PREFIX) :] for k in self.config.input_features if k.startswith(IMAGE_PREFIX)]

    @property
    def image_size(self) -> tuple[int, int]:
        shapes = {tuple(f.shape[-2:]) for k, f in self.config.input_features.items() if k.startswith(IMAGE_PREFIX)}
        if len(shapes) != 1:
            raise EvalError(f"the policy's cameras have different sizes {sorted(shapes)}; afp sim renders one size")
        return shapes.pop()


def load_policy_for_eval(policy_dir: str | Path, device: str = "cpu") -> LoadedPolicy:
    """Load a policy saved by LeRobot (``save_pretrained``) with its own processors, ready for rollouts."""
    from afp.extras import require_package

    require_package("lerobot", "lerobot")
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path = Path(policy_dir)
    if not (path / "config.json").exists():
        raise EvalError(f"{path} is not a saved LeRobot policy (no config.json); pass the folder save_pretrained wrote")
    cfg = PreTrainedConfig.from_pretrained(str(path))
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    policy.to(device).eval()
    try:
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}})
    except FileNotFoundError as e:
        raise EvalError(f"{path} has no saved pre/post-processors (policy_preprocessor.json): {e}") from e
    return LoadedPolicy(policy, pre, post, cfg, torch.device(device))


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


def loader_for_adapter(name: str) -> Callable[[str | Path], LoadedPolicy]:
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


def _strip_png(frames: list[np.ndarray], path: Path, success: bool) -> None:
    from PIL import Image

    row = np.concatenate(frames, axis=1)
    bar = np.zeros((4, row.shape[1], 3), np.uint8)
    bar[:] = (40, 180, 60) if success else (200, 40, 40)
    Image.fromarray(np.concatenate([row, bar], axis=0)).save(path)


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
    """Roll out ``loaded`` for ``episodes`` seeded scenes; write ``results.json`` and a PNG strip per rollout."""
    from lerobot.common.control_utils import predict_action

    from afp.sim.episode import make_env, robot_state
    from afp.sim.render import SceneRenderer

    setting = check_setting(setting)
    task = get_task(task_name)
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
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(task)
    steps_max = horizon or task.horizon
    renderer = None
    model_id = None
    results: list[RolloutResult] = []
    t0 = time.perf_counter()
    try:
        for i in range(episodes):
            ep_seed = seed + i
            env.afp_reset(ep_seed, setting)
            model = env.sim.model._model
            if renderer is None or model_id != id(model):
                if renderer is not None:
                    renderer.close()
                renderer = SceneRenderer(model, w, h)
                model_id = id(model)
            loaded.policy.reset()
            keep = set(np.linspace(0, steps_max - 1, strip_frames).astype(int).tolist())
            frames: list[np.ndarray] = []
            success, steps = False, 0
            for t in range(steps_max):
                obs = {f"{IMAGE_PREFIX}{c}": renderer.render(env.sim.data._data, c, segmentation=False).rgb for c in cameras}
                obs["observation.state"] = robot_state(env)
                if t in keep:
                    frames.append(obs[f"{IMAGE_PREFIX}{cameras[0]}"])
                action = predict_action(obs, loaded.policy, loaded.device, loaded.preprocessor, loaded.postprocessor, use_amp=False, task=task.instruction, robot_type="panda")
                a = np.clip(np.asarray(action.detach().cpu().numpy(), np.float64).reshape(-1)[:7], -1.0, 1.0)
                env.step(a)
                steps = t + 1
                if env._check_success():
                    success = True
                    break
            if len(frames) < strip_frames:
                frames.append(renderer.render(env.sim.data._data, cameras[0], segmentation=False).rgb)
            strip = out / f"rollout_{i:03d}_seed{ep_seed}.png"
            _strip_png(frames, strip, success)
            r = RolloutResult(i, ep_seed, success, steps, env.afp_distractor_classes, strip.name)
            results.append(r)
            if on_rollout is not None:
                on_rollout(r)
    finally:
        if renderer is not None:
            renderer.close()
        env.close()
    k = sum(r.success for r in results)
    lo, hi = wilson_interval(k, len(results))
    report = EvalReport(
        task=task.name, setting=setting, policy=policy_label, adapter=adapter, episodes=len(results), successes=k,
        success_rate=k / len(results), wilson95=(lo, hi), seed=seed, cameras=cameras, image_size=[h, w],
        seconds=time.perf_counter() - t0, rollouts=results,
    )  # fmt: skip
    (out / "results.json").write_text(json.dumps(asdict(report), indent=2))
    return report

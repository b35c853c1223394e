"""ID/OOD scenes: seeded task layouts and out-of-distribution mesh distractors.

An OOD scene adds 3-5 standalone robosuite mesh objects that have nothing to do with the task, each
with a random material (random colour, specularity, shininess, reflectance and a texture drawn from
robosuite's texture library), dropped at random table positions that keep clear of every task object
and of the gripper's start. Everything about a scene is a function of its episode seed: the same seed
gives the same task layout and the same distractors for every policy evaluated on it.

Because distractors change the MuJoCo model, an OOD reset is a hard reset (the model is rebuilt); an
ID reset keeps the model and only re-seeds the samplers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from afp.errors import UserError

DISTRACTOR_PREFIX = "distractor"

# Standalone mesh objects shipped with robosuite (class names in robosuite.models.objects).
DISTRACTOR_CLASSES: tuple[str, ...] = (
    "BottleObject",
    "CanObject",
    "LemonObject",
    "MilkObject",
    "BreadObject",
    "CerealObject",
    "RoundNutObject",
    "SquareNutObject",
)

SETTINGS = ("id", "ood")
# OOD split into its two parts (for tasks with a shortcut cue, e.g. lift_cue): the cue moved but no
# distractors, and distractors with the cue at its ID place. For tasks without a cue ``ood_cue`` is ID.
OOD_SPLITS = ("ood_cue", "ood_distractors")
ALL_SETTINGS = SETTINGS + OOD_SPLITS


class UnknownSettingError(UserError, ValueError):
    """A scene setting other than ``id``, ``ood``, ``ood_cue`` or ``ood_distractors``."""


def check_setting(setting: str) -> str:
    s = str(setting).lower()
    if s not in ALL_SETTINGS:
        raise UnknownSettingError(f"setting must be one of {ALL_SETTINGS}, got {setting!r}")
    return s


def has_distractors(setting: str) -> bool:
    """Whether scenes of this setting get the seed's OOD distractors."""
    return check_setting(setting) in ("ood", "ood_distractors")


def moves_cue(setting: str) -> bool:
    """Whether a task's shortcut cue leaves its ID place in this setting."""
    return check_setting(setting) in ("ood", "ood_cue")


@dataclass(frozen=True)
class DistractorSpec:
    """What one OOD distractor is, fixed by the seed before the model is built."""

    name: str
    cls: str
    rgba: tuple[float, float, float, float]
    specular: float
    shininess: float
    reflectance: float
    texture: str | None


@dataclass(frozen=True)
class DistractorPlan:
    items: tuple[DistractorSpec, ...] = field(default_factory=tuple)


def scene_rng(seed: int, stream: int) -> np.random.Generator:
    """Independent generator per purpose (0: task layout, 1: distractor choice, 2: distractor placement)."""
    return np.random.default_rng([int(seed), int(stream)])


def texture_library() -> list[str]:
    """robosuite's texture images usable as a cube texture (MuJoCo needs a square image for that)."""
    from PIL import Image

    from afp.sim.backend import import_robosuite

    robosuite = import_robosuite()

    root = Path(robosuite.__file__).parent / "models" / "assets" / "textures"
    out = []
    for p in sorted(root.glob("*.png")):
        with Image.open(p) as im:
            if im.width == im.height:
                out.append(str(p))
    return out


def plan_distractors(
    seed: int, *, count: tuple[int, int] = (3, 5), exclude: Sequence[str] = (), textures: Sequence[str] = ()
) -> DistractorPlan:
    """Pick how many distractors, which classes and which materials (no simulator needed)."""
    rng = scene_rng(seed, 1)
    pool = [c for c in DISTRACTOR_CLASSES if c not in set(exclude)]
    if not pool:
        raise ValueError("every distractor class is excluded for this task")
    n = int(rng.integers(count[0], count[1] + 1))
    classes = rng.choice(pool, size=n, replace=len(pool) < n)
    items = []
    for i, cls in enumerate(classes):
        rgb = rng.uniform(0.05, 1.0, size=3)
        tex = None
        if textures and rng.uniform() < 0.7:
            tex = str(textures[int(rng.integers(len(textures)))])
        items.append(
            DistractorSpec(
                name=f"{DISTRACTOR_PREFIX}{i}",
                cls=str(cls),
                rgba=(float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0),
                specular=float(rng.uniform(0.0, 1.0)),
                shininess=float(rng.uniform(0.0, 1.0)),
                reflectance=float(rng.uniform(0.0, 0.3)),
                texture=tex,
            )
        )
    return DistractorPlan(tuple(items))


def build_distractor(spec: DistractorSpec):
    """The robosuite object for ``spec``, its XML materials replaced by the random material."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    import robosuite.models.objects as objects

    obj = getattr(objects, spec.cls)(name=spec.name)
    rgba = " ".join(f"{v:.4f}" for v in spec.rgba)
    materials = obj.asset.findall("material")
    for mat in materials:
        mat.set("rgba", rgba)
        mat.set("specular", f"{spec.specular:.4f}")
        mat.set("shininess", f"{spec.shininess:.4f}")
        mat.set("reflectance", f"{spec.reflectance:.4f}")
        if spec.texture is None:
            mat.attrib.pop("texture", None)
    if spec.texture is not None:
        for tex in obj.asset.findall("texture"):
            if tex.get("file"):
                # One image on all six faces: any PNG works (a grid layout would need matching sizes).
                tex.set("file", spec.texture)
                tex.set("type", "cube")
                tex.attrib.pop("gridsize", None)
                tex.attrib.pop("gridlayout", None)
    for geom in obj.worldbody.iter("geom"):
        if geom.get("group") == "1" and geom.get("material") is None:
            geom.set("rgba", rgba)
    return obj


def footprint_radius(model, data, body_id: int) -> float:
    """Horizontal radius of a body's subtree around the body's position, from each geom's bounding box.

    Tighter than robosuite's ``horizontal_radius`` (0.11 m for a nut, whose handle is one side only) and
    than bounding spheres (which count height), so crowded OOD tables still fit 3-5 distractors.
    """
    centre = data.xpos[body_id, :2]
    sub = {b for b in range(model.nbody) if _is_descendant(model, b, body_id)}
    r = 0.0
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) not in sub:
            continue
        half = np.asarray(model.geom_aabb[g, 3:])
        rot = np.asarray(data.geom_xmat[g]).reshape(3, 3)
        c = data.geom_xpos[g] + rot @ np.asarray(model.geom_aabb[g, :3])
        # the box's corners in the world, projected on the table
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        xy = (corners @ rot.T)[:, :2] + c[:2]
        r = max(r, float(np.linalg.norm(xy - centre, axis=1).max()))
    return r


def _is_descendant(model, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return ancestor == 0


@dataclass(frozen=True)
class Keepout:
    """A disc on the table that distractors must not overlap."""

    xy: tuple[float, float]
    radius: float


def task_keepouts(model, data, relevant_roots: Sequence[str], gripper_xy: np.ndarray, gripper_radius: float = 0.10) -> list[Keepout]:
    """Discs around every task body (its full geometric extent) and around the gripper's start."""
    out = [Keepout((float(gripper_xy[0]), float(gripper_xy[1])), gripper_radius)]
    for name in relevant_roots:
        bid = model.body(name).id
        r = min(footprint_radius(model, data, bid), 0.25)
        out.append(Keepout((float(data.xpos[bid, 0]), float(data.xpos[bid, 1])), r))
    return out


def sample_distractor_poses(
    seed: int,
    radii: Sequence[float],
    keepouts: Sequence[Keepout],
    *,
    table_xy: tuple[float, float],
    half_extent: tuple[float, float],
    margin: float = 0.015,
    tries: int = 2000,
) -> list[tuple[float, float, float]]:
    """(x, y, yaw) per distractor by rejection sampling; raise if the table is too crowded."""
    rng = scene_rng(seed, 2)
    placed: list[Keepout] = list(keepouts)
    poses = []
    for i, r in enumerate(radii):
        for _ in range(tries):
            x = table_xy[0] + rng.uniform(-half_extent[0] + r, half_extent[0] - r)
            y = table_xy[1] + rng.uniform(-half_extent[1] + r, half_extent[1] - r)
            if all(np.hypot(x - k.xy[0], y - k.xy[1]) > r + k.radius + margin for k in placed):
                yaw = rng.uniform(-np.pi, np.pi)
                poses.append((float(x), float(y), float(yaw)))
                placed.append(Keepout((x, y), r))
                break
        else:
            raise RuntimeError(f"could not place distractor {i} clear of the task objects after {tries} tries (seed {seed})")
    return poses


def reseed_samplers(sampler, rng: np.random.Generator) -> None:
    """Point a robosuite placement sampler (and any nested ones) at ``rng``.

    robosuite builds its samplers once and keeps the generator they were built with across resets,
    so re-seeding ``env.rng`` alone would not change the layout.
    """
    if sampler is None:
        return
    if hasattr(sampler, "rng"):
        sampler.rng = rng
    for sub in getattr(sampler, "samplers", {}).values():
        reseed_samplers(sub, rng)

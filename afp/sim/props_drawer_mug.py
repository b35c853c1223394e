"""Props shared by the drawer tasks (Mug Cleanup, Coffee Preparation): a drawer cabinet and mugs.

Everything is built from MuJoCo primitives. The cabinet is a housing (top, bottom, back and two side
plates) with a drawer on a slide joint; the drawer's front carries a bar handle near its top edge. The
drawer opens along the cabinet's +y axis, i.e. sideways as the robot sees it, so the agent-view camera
(in front of the table, looking back at the robot) sees the handle and the drawer's inside.

Why the handle sits near the top of the drawer front: the Panda's hand is ~0.1 m thick and ~0.2 m long
above fingers that reach only ~0.034 m below it, and the expert always points the gripper down. A bar
lower on the front would put the hand into the cabinet's top before the fingers reach it.

The drawer is a child body of the housing, so MuJoCo's parent filter switches off drawer-housing
contacts; the slide joint's range keeps the drawer in place, its friction loss and damping keep it where
it is left. Objects in the drawer still collide with the housing (the cabinet's top stops a tall load).

The cabinet also carries a body ``<name>_sweep_root`` with one box in geom group 4 (not rendered, not
colliding, ~1 g): it spans the floor area the open drawer sweeps, so naming it in a task's
``keepout_bodies`` keeps OOD distractors out of the drawer's way.

Also here: the phases that operate the drawer (hook the handle and pull, push it shut), for any expert.
robosuite is imported inside functions only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afp.sim.backend import import_robosuite

# Cabinet geometry (metres, half sizes; x across the drawer front, y along the slide, z up).
CABINET = {
    "half": (0.11, 0.11, 0.07),  # housing outer half extents
    "plate": 0.006,  # half thickness of every housing plate
    "drawer_half": (0.094, 0.098, 0.05),  # drawer box (floor + walls), front outer face flush with the housing
    "drawer_plate": 0.005,
    "drawer_side_half_height": 0.03,  # side and back walls are lower than the front
    "front_plate": (0.104, 0.006),  # drawer front plate half width / half thickness; it reaches 2 mm below the top
    "handle_bar_half": (0.05, 0.007, 0.007),
    "handle_standoff": 0.04,  # gap between the drawer front and the bar (room for the closed fingers)
    "handle_below_top": 0.014,  # bar centre below the housing's top surface
    "travel": 0.17,  # slide range
    "open": 0.16,  # how far the expert pulls it out
    "closed_below": 0.01,  # "closed" means opened less than this
    "frictionloss": 1.0,
    "damping": 4.0,
}
CABINET_RGBA = {
    "housing": (0.45, 0.28, 0.15, 1.0),
    "drawer": (0.78, 0.6, 0.38, 1.0),
    "handle": (0.2, 0.2, 0.22, 1.0),
}


def _drawer_offsets() -> dict[str, float]:
    """Derived positions (in the cabinet's frame, relative to its centre) used by the scene and the expert."""
    hx, hy, hz = CABINET["half"]
    p = CABINET["plate"]
    dx, dy, dz = CABINET["drawer_half"]
    fy = CABINET["front_plate"][1]
    drawer_y = hy - dy  # front face flush with the housing's front edge when closed
    drawer_z = -hz + 2 * p + dz + 0.001  # just above the housing's bottom plate
    floor_top = drawer_z - dz + 2 * CABINET["drawer_plate"]
    bar_z = hz - CABINET["handle_below_top"]
    bar_y = hy + CABINET["handle_standoff"] + CABINET["handle_bar_half"][1]
    return {
        "drawer_y": drawer_y,
        "drawer_z": drawer_z,
        "floor_top": floor_top,  # drawer floor's top surface, cabinet frame
        "front_inner": hy - 2 * fy,  # the drawer front's inner face at opening 0, cabinet frame
        "bar_y": bar_y,  # handle bar centre at opening 0
        "bar_z": bar_z,
        "ceiling": hz - 2 * p,  # underside of the housing's top plate
        "interior_half_x": dx - CABINET["drawer_plate"],
        "interior_back": drawer_y - dy + 2 * CABINET["drawer_plate"],
    }


DRAWER = _drawer_offsets()


def _strip_to_invisible(obj, body_name: str) -> None:
    """Make every geom of ``body_name`` (already prefixed) non-rendered, non-colliding and near-massless."""
    for body in obj.get_obj().iter("body"):
        if body.get("name") != body_name:
            continue
        for geom in body.findall("geom"):
            geom.set("group", "4")
            geom.set("contype", "0")
            geom.set("conaffinity", "0")
            geom.set("rgba", "0 0 0 0")
            geom.set("density", "1")


def drawer_cabinet_object(name: str = "cabinet", side_wall_half_height: float | None = None):
    """A cabinet with a sliding drawer (joint ``<name>_drawer_slide``, 0 = closed, + = open, metres).

    ``side_wall_half_height`` overrides the drawer's side and back walls (default
    ``CABINET["drawer_side_half_height"]``): a small load grasped low needs lower walls, since the
    hand's 0.21 m length reaches past them.

    Bodies: ``<name>_root`` (free), ``<name>_housing_root``, ``<name>_drawer_root`` (slides along the
    cabinet's +y), ``<name>_sweep_root`` (the invisible keep-out box in front of the drawer).
    """
    import_robosuite()
    from robosuite.models.objects import CompositeBodyObject, CompositeObject
    from robosuite.utils.mjcf_utils import array_to_string

    hx, hy, hz = CABINET["half"]
    p = CABINET["plate"]
    housing = CompositeObject(
        name="housing",
        total_size=[hx, hy, hz],
        geom_types=["box"] * 5,
        geom_sizes=[[hx, hy, p], [hx, hy, p], [p, hy, hz - 2 * p], [p, hy, hz - 2 * p], [hx - 2 * p, p, hz - 2 * p]],
        geom_locations=[[0, 0, -hz + p], [0, 0, hz - p], [-hx + p, 0, 0], [hx - p, 0, 0], [0, -hy + p, 0]],
        locations_relative_to_center=True,
        obj_types="all",
        rgba=list(CABINET_RGBA["housing"]),
        density=3000.0,
        joints=None,
    )
    dx, dy, dz = CABINET["drawer_half"]
    q = CABINET["drawer_plate"]
    sh = CABINET["drawer_side_half_height"] if side_wall_half_height is None else float(side_wall_half_height)
    fx, fy = CABINET["front_plate"]
    fz = (hz - 0.002 - (DRAWER["drawer_z"] - dz)) / 2  # from the drawer's floor to just below the top
    bx, by, bz = CABINET["handle_bar_half"]
    so = CABINET["handle_standoff"]
    bar_z_local = DRAWER["bar_z"] - DRAWER["drawer_z"]
    side_z = -dz + 2 * q + sh
    front_z = fz - dz  # the front plate starts at the drawer's floor
    drawer_rgba, handle_rgba = list(CABINET_RGBA["drawer"]), list(CABINET_RGBA["handle"])
    parts = [
        ([dx, dy, q], [0, 0, -dz + q], drawer_rgba),  # floor
        ([q, dy, sh], [-dx + q, 0, side_z], drawer_rgba),  # side walls
        ([q, dy, sh], [dx - q, 0, side_z], drawer_rgba),
        ([dx - 2 * q, q, sh], [0, -dy + q, side_z], drawer_rgba),  # back wall
        ([fx, fy, fz], [0, dy - fy, front_z], drawer_rgba),  # front plate, outer face at +dy
        ([bx, by, bz], [0, dy + so + by, bar_z_local], handle_rgba),  # handle bar
        ([0.006, so / 2, 0.006], [-bx + 0.006, dy + so / 2, bar_z_local], handle_rgba),  # standoffs
        ([0.006, so / 2, 0.006], [bx - 0.006, dy + so / 2, bar_z_local], handle_rgba),
    ]
    drawer = CompositeObject(
        name="drawer",
        total_size=[fx, dy + so + 2 * by, max(dz, fz)],
        geom_types=["box"] * len(parts),
        geom_sizes=[s for s, _, _ in parts],
        geom_locations=[loc for _, loc, _ in parts],
        geom_rgbas=[c for _, _, c in parts],
        locations_relative_to_center=True,
        obj_types="all",
        density=500.0,
        joints=None,
    )
    sweep_half = (hx, (CABINET["travel"] + so + 2 * by) / 2, 0.01)
    sweep = CompositeObject(
        name="sweep", total_size=list(sweep_half), geom_types=["box"], geom_sizes=[list(sweep_half)],
        geom_locations=[[0, 0, 0]], locations_relative_to_center=True, obj_types="collision", density=1.0, joints=None,
    )  # fmt: skip
    slide = {
        "name": "drawer_slide", "type": "slide", "axis": "0 1 0", "pos": "0 0 0", "limited": "true",
        "range": array_to_string([0.0, CABINET["travel"]]), "frictionloss": str(CABINET["frictionloss"]),
        "damping": str(CABINET["damping"]), "armature": "0.01",
    }  # fmt: skip
    cabinet = CompositeBodyObject(
        name=name,
        objects=[housing, drawer, sweep],
        object_locations=[np.zeros(3), np.array([0.0, DRAWER["drawer_y"], DRAWER["drawer_z"]]), np.array([0.0, hy + sweep_half[1], -hz + 0.011])],
        object_quats=[None, None, None],
        object_parents=[None, housing.root_body, None],  # drawer under the housing: parent filter, no contacts
        body_joints={drawer.root_body: [slide]},
    )
    _strip_to_invisible(cabinet, f"{name}_{sweep.root_body}")
    return cabinet


# -- mugs ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MugVariant:
    """One mug of the O2 set: a cylinder body, an optional C-shaped handle on its local +x, a dark top."""

    name: str
    radius: float
    half_height: float
    handle: bool
    rgba: tuple[float, float, float, float]

    @property
    def handle_reach(self) -> float:
        """How far the handle sticks out of the body (0 without a handle)."""
        return MUG_HANDLE_REACH if self.handle else 0.0


MUG_HANDLE_REACH = 0.022
# Radii stay <= 0.03 m: the Panda opens to 0.08 m and its fingers need a few mm either side.
MUG_VARIANTS: tuple[MugVariant, ...] = (
    MugVariant("classic", 0.028, 0.042, True, (0.1, 0.65, 0.7, 1.0)),
    MugVariant("tall", 0.024, 0.045, True, (0.15, 0.3, 0.85, 1.0)),
    MugVariant("wide", 0.030, 0.032, True, (0.85, 0.15, 0.15, 1.0)),
    MugVariant("cup", 0.026, 0.036, False, (0.2, 0.7, 0.3, 1.0)),
    MugVariant("espresso", 0.025, 0.029, True, (0.95, 0.75, 0.15, 1.0)),
    MugVariant("tumbler", 0.027, 0.044, False, (0.6, 0.3, 0.75, 1.0)),
)
MUG_VARIANT_STREAM = 3  # scene_rng stream of the mug choice (0-2 are the layout and the distractors)


def mug_variant_for_seed(seed: int, variants: tuple[MugVariant, ...] = MUG_VARIANTS) -> int:
    """Index of the mug an episode seed gets (its own generator, so the layout stays independent)."""
    from afp.sim.scene import scene_rng

    return int(scene_rng(seed, MUG_VARIANT_STREAM).integers(len(variants)))


def mug_object(name: str, variant: MugVariant, density: float = 600.0):
    """A mug from primitives; its root body ``<name>_root`` sits at the body cylinder's centre."""
    import_robosuite()
    from robosuite.models.objects import CompositeObject

    r, hh = variant.radius, variant.half_height
    dark = [0.12, 0.08, 0.06, 1.0]
    types, sizes, locs, rgbas = ["cylinder", "cylinder"], [[r, hh], [r - 0.004, 0.001]], [[0, 0, 0], [0, 0, hh]], [list(variant.rgba), dark]
    if variant.handle:
        reach = MUG_HANDLE_REACH
        arm_half = (reach / 2 + 0.002, 0.004, 0.004)
        for z in (0.55 * hh, -0.55 * hh):
            types.append("box")
            sizes.append(list(arm_half))
            locs.append([r + reach / 2 - 0.002, 0.0, z])
            rgbas.append(list(variant.rgba))
        types.append("box")
        sizes.append([0.004, 0.004, 0.55 * hh + 0.004])
        locs.append([r + reach - 0.004, 0.0, 0.0])
        rgbas.append(list(variant.rgba))
    half_xy = r + variant.handle_reach
    return CompositeObject(
        name=name, total_size=[half_xy, half_xy, hh], geom_types=types, geom_sizes=sizes, geom_locations=locs,
        geom_rgbas=rgbas, locations_relative_to_center=True, obj_types="all", density=density,
        geom_frictions=[(1.5, 0.005, 0.0001)] * len(types),
    )  # fmt: skip


# -- reading the drawer's state ----------------------------------------------------------------------
def cabinet_frame(sim, cabinet: str = "cabinet") -> tuple[np.ndarray, np.ndarray]:
    """(position, rotation) of the cabinet's root body in the world (``sim`` is an experts.Sim)."""
    bid = sim.model.body(f"{cabinet}_root").id
    return sim.data.xpos[bid].copy(), sim.data.xmat[bid].reshape(3, 3).copy()


def drawer_opening(sim, cabinet: str = "cabinet") -> float:
    """How far the drawer is pulled out (metres; 0 = closed)."""
    j = sim.model.joint(f"{cabinet}_drawer_slide")
    return float(sim.data.qpos[j.qposadr[0]])


def cabinet_point(sim, local, cabinet: str = "cabinet") -> np.ndarray:
    pos, rot = cabinet_frame(sim, cabinet)
    return pos + rot @ np.asarray(local, float)


def point_in_drawer(sim, world_point: np.ndarray, cabinet: str = "cabinet") -> np.ndarray:
    """``world_point`` in the drawer's frame (origin: the drawer floor's top centre, axes of the cabinet)."""
    pos, rot = cabinet_frame(sim, cabinet)
    local = rot.T @ (np.asarray(world_point, float) - pos)
    return local - np.array([0.0, DRAWER["drawer_y"] + drawer_opening(sim, cabinet), DRAWER["floor_top"]])


def drop_point_in_drawer(sim, cabinet: str = "cabinet") -> np.ndarray:
    """World point on the drawer floor, centred in the part the open drawer exposes in front of the cabinet."""
    opening = drawer_opening(sim, cabinet)
    front = CABINET["half"][1]  # housing front edge
    inner = DRAWER["front_inner"] + opening
    return cabinet_point(sim, [0.0, (front + inner) / 2 + 0.004, DRAWER["floor_top"]], cabinet)


def wrist_safe_yaw(sim, yaw: float, period: float = np.pi, joint: str = "robot0_joint7") -> float:
    """Of the eef yaws ``yaw + k * period`` reachable by a turn of less than half a circle, the one
    that leaves the last wrist joint nearest the middle of its range.

    With the gripper pointing down, turning the eef's yaw by d turns the Panda's joint 7 by about -d.
    The drawer tasks reach far to the side, where the other joints already wind joint 7 up: the yaw
    nearest the current one can need more than its +-2.9 rad, and the arm then stalls at the limit.
    """
    from afp.sim.experts import nearest_symmetric_yaw

    q = float(sim.data.qpos[sim.model.joint(joint).qposadr[0]])
    current = sim.eef_yaw
    base = nearest_symmetric_yaw(yaw, current, period)
    options = [base + k * period for k in (-1, 0, 1) if abs(base + k * period - current) < np.pi - 1e-3]
    return float(min(options, key=lambda c: abs(q - (c - current))))


def fingers_along_cabinet_x(sim, cabinet: str = "cabinet") -> float:
    """Eef yaw that lines the finger axis up with the cabinet's x (along the drawer front)."""
    _, rot = cabinet_frame(sim, cabinet)
    cab_yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
    return wrist_safe_yaw(sim, cab_yaw - (sim.finger_axis_yaw - sim.eef_yaw))


# -- drawer phases -------------------------------------------------------------------------------------
HOOK_INSIDE = 0.02  # eef this far in front of the drawer's front face: the closed fingers sit behind the bar
EEF_ABOVE_BAR = 0.004  # the fingertips reach ~0.010 m below the eef: they end near the bar's bottom


def _bar(sim, opening: float | None, cabinet: str) -> np.ndarray:
    o = drawer_opening(sim, cabinet) if opening is None else opening
    return np.array([0.0, DRAWER["bar_y"] + o, DRAWER["bar_z"]])


def hook_point(sim, opening: float | None = None, cabinet: str = "cabinet") -> np.ndarray:
    """Eef target between the drawer front and its handle bar (``opening``: where the drawer is, or would be)."""
    by = CABINET["handle_bar_half"][1]
    local = _bar(sim, opening, cabinet) + np.array([0.0, -(by + CABINET["handle_standoff"] - HOOK_INSIDE), EEF_ABOVE_BAR])
    return cabinet_point(sim, local, cabinet)


def push_point(sim, opening: float | None = None, cabinet: str = "cabinet") -> np.ndarray:
    """Eef target just outside the handle bar, from where moving along -y pushes the drawer shut."""
    by = CABINET["handle_bar_half"][1]
    local = _bar(sim, opening, cabinet) + np.array([0.0, by + 0.02, EEF_ABOVE_BAR])
    return cabinet_point(sim, local, cabinet)


def open_drawer_phases(first_index: int = 0, cabinet: str = "cabinet", opening: float | None = None) -> list:
    """Close the fingers, lower them behind the handle bar, pull the drawer out, lift clear.

    A pull that leaves the drawer less than 80% open goes back to the first phase (the hook slipped).
    """
    from afp.sim.experts import CLOSE, Phase

    target = CABINET["open"] if opening is None else opening
    yaw = lambda s: fingers_along_cabinet_x(s, cabinet)  # noqa: E731
    return [
        Phase("hook_above", lambda s: hook_point(s, cabinet=cabinet) + np.array([0, 0, 0.07]), CLOSE, yaw=yaw, tol=0.012, max_steps=100),
        Phase("hook_down", lambda s: hook_point(s, cabinet=cabinet), CLOSE, tol=0.006, max_steps=50, speed=0.3),
        Phase("pull", lambda s: hook_point(s, target + 0.01, cabinet), CLOSE, tol=0.008, max_steps=140, speed=0.25,
              done_when=lambda s: drawer_opening(s, cabinet) >= target,
              verify=lambda s: drawer_opening(s, cabinet) >= 0.8 * target, retry_from=first_index),
        Phase("unhook", None, CLOSE, offset=(0.0, 0.0, 0.07), tol=0.015, max_steps=40),
    ]  # fmt: skip


def close_drawer_phases(first_index: int, cabinet: str = "cabinet") -> list:
    """From beyond the handle bar, push the drawer shut along the cabinet's -y, then rise clear."""
    from afp.sim.experts import CLOSE, Phase

    yaw = lambda s: fingers_along_cabinet_x(s, cabinet)  # noqa: E731
    closed = CABINET["closed_below"]
    return [
        Phase("push_above", lambda s: push_point(s, cabinet=cabinet) + np.array([0, 0, 0.07]), CLOSE, yaw=yaw, tol=0.012, max_steps=100),
        Phase("push_down", lambda s: push_point(s, cabinet=cabinet), CLOSE, tol=0.006, max_steps=50, speed=0.3),
        Phase("push", lambda s: push_point(s, -0.02, cabinet), CLOSE, tol=0.006, max_steps=140, speed=0.3,
              done_when=lambda s: drawer_opening(s, cabinet) < 0.3 * closed,
              verify=lambda s: drawer_opening(s, cabinet) < closed, retry_from=first_index),
        Phase("retreat", None, CLOSE, offset=(0.0, 0.06, 0.06), tol=0.015, max_steps=40),
    ]  # fmt: skip


"""Threading D1: pick up a needle and push its tip through a ring held up by a tripod.

Our own scene from MuJoCo primitives (MimicGen's task code is not usable here):

* the **needle** is one rigid body along its local x axis: a thick box handle (blue) and a long thin box
  tip (red) ending at ``+x``; it lies flat on the table, the tip cantilevered a few mm above it;
* the **tripod** is one rigid, heavy body: three splayed legs on flat feet, a short post and, on top, a
  ring made of four thin boxes around a square hole. The ring stands upright; its axis (the line a
  needle must follow through the hole) is the tripod's local x axis, horizontal.

Success is geometric and physical: the needle's tip end is at least :data:`MIN_DEPTH` past the ring's
mid-plane on the far side from the handle, the needle crosses that plane with the tip's sides inside
the hole (:data:`MAX_OFFSET`, 2 mm of contact slack), and the tripod still stands; the ring can be
threaded from either side. The hole is 2.2 times the tip's width, so the tip goes through only when it
is lined up with the hole (the frame stops it otherwise), while the OSC expert's few-millimetre
tracking error still fits. As in MimicGen's task, the needle may stay in the gripper.

The scripted expert grasps the handle from above with the fingers across it, lifts, turns the wrist so
the needle points along the ring's axis (from whichever side keeps the push away from the robot's
base), lowers the tip to a pre-insertion point in front of the hole and pushes it through along the
axis. robosuite is imported only inside the factories.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from afp.sim.taskspec import PANDA_START_YAW, TaskSpec, base_kwargs

# Geometry (metres, half sizes). Needle: handle + tip along x, total length 2 * (handle_x + tip_x).
THREADING: dict[str, Any] = {
    "handle_half": (0.035, 0.012, 0.013),
    "tip_half": (0.045, 0.005, 0.005),
    "hole_half": 0.011,  # the square hole in the ring: 22 mm across for a 10 mm tip (2.2x)
    "ring_bar_half": 0.007,  # half width of the four bars around the hole
    "ring_thick_half": 0.006,  # half thickness of the ring along its axis
    "ring_height": 0.10,  # ring centre above the table
    "hub_height": 0.06,  # where the three legs meet
    "foot_radius": 0.055,  # feet centres from the tripod's centre
    "foot_half": (0.015, 0.015, 0.006),
    "leg_radius": 0.005,
    "post_half": 0.006,
}
MIN_DEPTH = 0.015  # the tip end must be this far past the ring's mid-plane (~1 cm past its back face)
# ... and the needle must cross the mid-plane with the tip's sides inside the hole (2 mm of contact slack):
MAX_OFFSET = THREADING["hole_half"] - THREADING["tip_half"][1] + 0.002
PRE_INSERT = 0.04  # the expert holds the tip end this far in front of the ring's mid-plane before pushing
PUSH_DEPTH = 0.035  # and pushes until the needle crosses the ring's centre this far behind its tip end
AXIS_STEP = 0.02  # how far ahead on the ring's axis the expert's insertion target runs (m)
CARRY_Z = 0.19  # eef height above the table while the needle is carried (clear of the ring's top)

NEEDLE_X = (-0.20, 0.0)
NEEDLE_Y = (-0.22, 0.22)
TRIPOD_X = (0.0, 0.14)
TRIPOD_Y = (-0.20, 0.20)


def needle_length_half() -> float:
    return THREADING["handle_half"][0] + THREADING["tip_half"][0]


def needle_local_points() -> dict[str, np.ndarray]:
    """Points on the needle in its body frame (origin at the centre of its bounding box)."""
    hx, _, _ = THREADING["handle_half"]
    L = needle_length_half()
    return {"handle": np.array([-L + hx, 0.0, 0.0]), "tip_end": np.array([L, 0.0, 0.0])}


def tripod_total_half_height() -> float:
    g = THREADING
    return 0.5 * (g["ring_height"] + g["hole_half"] + 2 * g["ring_bar_half"])


def ring_local_centre() -> np.ndarray:
    """The ring's centre in the tripod's body frame (origin at the centre of its bounding box)."""
    return np.array([0.0, 0.0, THREADING["ring_height"] - tripod_total_half_height()])


def needle_object(name: str = "needle"):
    """A box handle and a thin box tip along x; the handle's bottom is the needle's bottom."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.objects import CompositeObject

    hx, hy, hz = THREADING["handle_half"]
    tx, ty, tz = THREADING["tip_half"]
    L = needle_length_half()
    return CompositeObject(
        name=name, total_size=[L, hy, hz], geom_types=["box", "box"], geom_sizes=[[hx, hy, hz], [tx, ty, tz]],
        geom_locations=[[-L + hx, 0.0, 0.0], [L - tx, 0.0, 0.0]], geom_names=["handle", "tip"],
        geom_rgbas=[[0.15, 0.35, 0.9, 1.0], [0.9, 0.1, 0.1, 1.0]], locations_relative_to_center=True,
        density=[500.0, 500.0], geom_frictions=[(1.5, 0.005, 0.0001), (0.6, 0.005, 0.0001)],
    )  # fmt: skip


def _quat_z_to(v: np.ndarray) -> list[float]:
    """(w, x, y, z) quaternion turning the +z axis onto the direction ``v`` (cylinder legs)."""
    v = np.asarray(v, float) / np.linalg.norm(v)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, v)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        return [1.0, 0.0, 0.0, 0.0]
    angle = np.arctan2(s, float(z @ v))
    axis = axis / s
    return [float(np.cos(angle / 2)), *(float(a) for a in np.sin(angle / 2) * axis)]


def tripod_object(name: str = "tripod"):
    """Three legs on flat feet, a post, and an upright square ring (axis along the tripod's local x)."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.objects import CompositeObject

    g = THREADING
    H = tripod_total_half_height()
    z0 = -H  # the table, in the body frame
    a, w, t = g["hole_half"], g["ring_bar_half"], g["ring_thick_half"]
    outer = a + 2 * w
    rc = ring_local_centre()
    fx, fy, fz = g["foot_half"]
    hub = np.array([0.0, 0.0, z0 + g["hub_height"]])
    types, sizes, locs, quats, names, rgbas, dens = [], [], [], [], [], [], []

    def add(kind, size, loc, quat, nm, rgba, density):
        types.append(kind), sizes.append(list(size)), locs.append([float(c) for c in loc])
        quats.append(quat), names.append(nm), rgbas.append(rgba), dens.append(density)

    ring_rgba, leg_rgba = [1.0, 0.75, 0.05, 1.0], [0.25, 0.25, 0.28, 1.0]
    # ring: top/bottom bars span the full outer width, side bars fill between them
    for k, dz in (("top", 1), ("bottom", -1)):
        add("box", (t, outer, w), rc + [0.0, 0.0, dz * (a + w)], None, f"ring_{k}", ring_rgba, 1500.0)
    for k, dy in (("left", 1), ("right", -1)):
        add("box", (t, w, a), rc + [0.0, dy * (a + w), 0.0], None, f"ring_{k}", ring_rgba, 1500.0)
    # post from the hub up into the ring's bottom bar
    p = g["post_half"]
    post_bottom, post_top = hub[2] - 0.005, rc[2] - a - w
    add("box", (p, p, (post_top - post_bottom) / 2), [0.0, 0.0, (post_top + post_bottom) / 2], None, "post", leg_rgba, 4000.0)
    # three legs from the hub down to the feet (at 90, 210, 330 deg: none lies along the ring's axis)
    for i, yaw in enumerate(np.deg2rad([90.0, 210.0, 330.0])):
        foot = np.array([g["foot_radius"] * np.cos(yaw), g["foot_radius"] * np.sin(yaw), z0 + fz])
        add("box", (fx, fy, fz), foot, None, f"foot{i}", leg_rgba, 8000.0)
        top = foot + [0.0, 0.0, fz]
        d = hub - top
        add("cylinder", (g["leg_radius"], np.linalg.norm(d) / 2), (hub + top) / 2, _quat_z_to(d), f"leg{i}", leg_rgba, 4000.0)
    half_xy = g["foot_radius"] + max(fx, fy) * np.sqrt(2)
    return CompositeObject(
        name=name, total_size=[half_xy, half_xy, H], geom_types=types, geom_sizes=sizes, geom_locations=locs,
        geom_quats=quats, geom_names=names, geom_rgbas=rgbas, density=dens, locations_relative_to_center=True,
        geom_frictions=[(1.2, 0.005, 0.0001)] * len(types),
    )  # fmt: skip


@lru_cache(maxsize=None)
def threading_class() -> type:
    """Threading: robosuite's Stack reduced to robot + table, with our needle and tripod."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.placement_samplers import SequentialCompositeSampler

    from afp.sim.envs import robot_on_table, table_top_class, uniform_sampler

    class Threading(table_top_class()):
        def _load_model(self) -> None:
            arena = robot_on_table(self)
            self.needle = needle_object()
            self.tripod = tripod_object()
            if self.placement_initializer is None:
                s = SequentialCompositeSampler(name="ObjectSampler")
                s.append_sampler(uniform_sampler("TripodSampler", [self.tripod], TRIPOD_X, TRIPOD_Y, self.table_offset, z_offset=0.002))
                s.append_sampler(uniform_sampler("NeedleSampler", [self.needle], NEEDLE_X, NEEDLE_Y, self.table_offset, z_offset=0.002))
                self.placement_initializer = s
            else:
                self.placement_initializer.reset()
                self.placement_initializer.add_objects_to_sampler("TripodSampler", self.tripod)
                self.placement_initializer.add_objects_to_sampler("NeedleSampler", self.needle)
            self.model = ManipulationTask(
                mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=[self.tripod, self.needle]
            )

        def _setup_references(self) -> None:
            super()._setup_references()
            self.needle_body_id = self.sim.model.body_name2id(self.needle.root_body)
            self.tripod_body_id = self.sim.model.body_name2id(self.tripod.root_body)

        def _pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
            return np.array(self.sim.data.body_xpos[body_id]), np.array(self.sim.data.body_xmat[body_id]).reshape(3, 3)

        def threading_state(self) -> dict[str, float]:
            """Where the needle is relative to the ring (what the success check and tests read).

            ``depth``: how far the tip end is past the ring's mid-plane, on the side away from the
            handle (negative: not through). ``offset``: the larger of the two in-plane distances
            (along the ring's y and z) from the ring's centre to where the needle's axis crosses
            the mid-plane. ``upright``: cosine of the tripod's tilt.
            """
            pn, rn = self._pose(self.needle_body_id)
            pt, rt = self._pose(self.tripod_body_id)
            pts = needle_local_points()
            tip, handle = pn + rn @ pts["tip_end"], pn + rn @ pts["handle"]
            centre, axis = pt + rt @ ring_local_centre(), rt[:, 0]
            s_tip, s_handle = float((tip - centre) @ axis), float((handle - centre) @ axis)
            u = rn[:, 0]
            along = float(u @ axis)
            if s_tip * s_handle >= 0 or abs(along) < 1e-6:  # tip and handle on the same side: not through
                return {"depth": -abs(s_tip), "offset": np.inf, "upright": float(rt[2, 2]), "along": abs(along)}
            cross = tip - u * (s_tip / along)
            d = cross - centre
            offset = max(abs(float(d @ rt[:, 1])), abs(float(d @ rt[:, 2])))
            return {"depth": abs(s_tip), "offset": offset, "upright": float(rt[2, 2]), "along": abs(along)}

        def _check_success(self) -> bool:
            st = self.threading_state()
            return bool(st["depth"] >= MIN_DEPTH and st["offset"] < MAX_OFFSET and st["upright"] > np.cos(np.deg2rad(20)))

    return Threading


def _threading_env():
    return threading_class(), base_kwargs()


# -- expert --------------------------------------------------------------------------------------------
# The eef yaws the expert may use, relative to the Panda's home yaw plus the azimuth (seen from the robot's
# base) of where the eef will be. The wrist (joint 7) starts at 0.79 of its +-2.90 rad and lowering the
# eef yaw raises it, so the room is about [-2.1, +3.7] rad; the margins absorb what the other joints add.
YAW_LOW, YAW_HIGH = -1.85, 3.3
MAX_WRIST_TURN = 2 * np.pi - 0.6  # one turn is split in two phases; each half must stay below half a turn


def _body_rot(s, name: str) -> np.ndarray:
    return s.data.xmat[s.model.body(name).id].reshape(3, 3).copy()


def _needle_point(s, local: np.ndarray) -> np.ndarray:
    return s.body_pos("needle_root") + _body_rot(s, "needle_root") @ local


def _ring(s) -> tuple[np.ndarray, np.ndarray]:
    rot = _body_rot(s, "tripod_root")
    return s.body_pos("tripod_root") + rot @ ring_local_centre(), rot[:, 0]


def _needle_dir(s) -> np.ndarray:
    return _body_rot(s, "needle_root")[:, 0]


def plan_yaws(
    needle_yaw: float, ring_axis_yaw: float, finger_offset: float, current: float, *,
    grasp_azimuth: float = 0.0, push_azimuth=lambda push: 0.0, home: float | None = None,
) -> tuple[float, float, float]:
    """Choose the grasp yaw, the wrist turn after the grasp and the push direction.

    The fingers must close across the handle (eef yaws half a turn apart); the ring can be threaded
    from either side (two push directions); the wrist may turn either way round (a turn and the same
    turn minus a full circle both point the tip along the push). Prefer pushes away from the robot (the
    far side of the ring is out of the Panda's reach), then wrist yaws inside [YAW_LOW, YAW_HIGH] around
    home + the azimuth of where the eef will be (``grasp_azimuth``, ``push_azimuth(push)``), then the
    least wrist travel. When nothing fits, the choice with the most room left.
    Returns ``(grasp_eef_yaw, turn, push_dir_yaw)``, all unwrapped (``turn`` may exceed half a circle).
    """  # fmt: skip
    from afp.sim.experts import nearest_symmetric_yaw, wrap
    home = PANDA_START_YAW if home is None else home
    best, best_key = None, None
    base = nearest_symmetric_yaw(needle_yaw + np.pi / 2 - finger_offset, current, np.pi)
    for k in (-2, -1, 0, 1, 2):
        g = base + k * np.pi
        if abs(g - current) > MAX_WRIST_TURN:
            continue
        for m in (0, 1):
            push = wrap(ring_axis_yaw + m * np.pi)
            for j in (-1, 0, 1):
                turn = wrap(push - needle_yaw) + 2 * np.pi * j
                if abs(turn) > MAX_WRIST_TURN:
                    continue
                rel = (g - home - grasp_azimuth, g + turn - home - push_azimuth(push))
                slack = min(min(r - YAW_LOW, YAW_HIGH - r) for r in rel)
                away = np.cos(push) > -0.2  # not towards the robot's base
                key = (not away, slack < 0, -slack if slack < 0 else abs(g - current) + abs(turn))
                if best_key is None or key < best_key:
                    best, best_key = (float(g), float(turn), float(push)), key
    return best


def _threading_expert(sim):
    from afp.sim.experts import CLOSE, OPEN, Phase, PhaseMachine, above, carry, wrap, yaw_of

    env = sim.env
    pts = needle_local_points()
    plan: dict[str, float] = {}
    start: dict[str, float] = {}
    handle = lambda s: _needle_point(s, pts["handle"])  # noqa: E731
    tip = lambda s: _needle_point(s, pts["tip_end"])  # noqa: E731
    table_z = float(env.table_offset[2])

    def orient_yaw(s) -> float:
        needle_yaw = yaw_of(_body_rot(s, "needle_root"))
        centre, axis = _ring(s)
        base = s.body_pos("robot0_base")
        h = handle(s)
        reach = PRE_INSERT + float(np.linalg.norm(pts["tip_end"] - pts["handle"]))

        def push_azimuth(push: float) -> float:
            eef = centre[:2] - reach * np.array([np.cos(push), np.sin(push)])
            return float(np.arctan2(eef[1] - base[1], eef[0] - base[0]))

        g, turn, push = plan_yaws(
            needle_yaw, float(np.arctan2(axis[1], axis[0])), s.finger_axis_yaw - s.eef_yaw, s.eef_yaw,
            grasp_azimuth=float(np.arctan2(h[1] - base[1], h[0] - base[0])), push_azimuth=push_azimuth,
        )  # fmt: skip
        plan.update(grasp=g, turn=turn, push=push)
        return s.eef_yaw + 0.5 * (g - s.eef_yaw)  # halfway: the phase machine turns the short way

    def descend_target(s) -> np.ndarray:
        start["z"] = float(handle(s)[2])
        return handle(s) + np.array([0.0, 0.0, 0.002])

    def lifted(s) -> bool:
        return float(handle(s)[2]) > start.get("z", np.inf) + 0.05

    def push_vec(s) -> np.ndarray:
        return np.array([np.cos(plan["push"]), np.sin(plan["push"]), 0.0])

    def pre_insert(s) -> np.ndarray:
        centre, _ = _ring(s)
        return centre - PRE_INSERT * push_vec(s)

    def remaining(s, expected: float) -> float:
        """The wrist turn that still points the tip along the push, taken the way round ``expected`` is."""
        d = _needle_dir(s)
        left = wrap(plan["push"] - float(np.arctan2(d[1], d[0])))
        return left + 2 * np.pi * round((expected - left) / (2 * np.pi))

    def half_turn(s) -> float:
        return s.eef_yaw + 0.5 * remaining(s, plan["turn"])

    def full_turn(s) -> float:
        return s.eef_yaw + remaining(s, 0.5 * plan["turn"])

    def aim_yaw(s) -> float:
        return s.eef_yaw + remaining(s, 0.0)

    def crossing(s) -> np.ndarray:
        # the point on the needle's axis PUSH_DEPTH behind its tip end: pushed onto the ring's centre
        return tip(s) - PUSH_DEPTH * _needle_dir(s)

    def high(target):
        return lambda s: np.array([*target(s)[:2], table_z + CARRY_Z])

    def along_axis(held, final: float):
        """Eef target moving ``held`` onto the ring's axis, then a step along it towards ``final``.

        The phase machine clips each action component on its own, which bends a long straight move
        into a diagonal; a near target (one step ahead on the axis) keeps the push on the axis.
        """

        def target(s) -> np.ndarray:
            centre, _ = _ring(s)
            n = push_vec(s)
            h = held(s)
            along = float((h - centre) @ n)
            goal = centre + n * (along + float(np.clip(final - along, -AXIS_STEP, AXIS_STEP)))
            return s.eef_pos + goal - h

        return target

    threaded = lambda s: bool(env._check_success())  # noqa: E731
    phases = [
        Phase("orient", None, OPEN, yaw=orient_yaw, tol=0.03, max_steps=40),
        Phase("approach", above(handle, 0.10), OPEN, yaw=lambda s: plan["grasp"], tol=0.015, max_steps=80),
        Phase("descend", descend_target, OPEN, tol=0.008, max_steps=40, speed=0.3),
        Phase("grasp", None, CLOSE, hold=10, tol=0.03, max_steps=15),
        Phase("lift", lambda s: np.array([*s.eef_pos[:2], table_z + CARRY_Z]), CLOSE, tol=0.02, max_steps=60, verify=lifted, retry_from=0),
        Phase("turn", None, CLOSE, yaw=half_turn, tol=0.03, max_steps=40),
        Phase("turn_more", None, CLOSE, yaw=full_turn, tol=0.03, max_steps=40),
        Phase("transport", carry(tip, high(pre_insert)), CLOSE, yaw=aim_yaw, tol=0.01, max_steps=120),
        Phase("lower", carry(tip, pre_insert), CLOSE, yaw=aim_yaw, tol=0.004, max_steps=80, speed=0.25),
        Phase("withdraw", along_axis(tip, -PRE_INSERT), CLOSE, tol=0.004, max_steps=60, speed=0.2),
        Phase("align", carry(tip, pre_insert), CLOSE, yaw=aim_yaw, tol=0.003, hold=3, max_steps=30, speed=0.15),
        Phase("insert", along_axis(crossing, 0.0), CLOSE, tol=0.003, hold=5, max_steps=100, speed=0.2,
              verify=threaded, retry_from=9),
        Phase("hold", None, CLOSE, hold=15, tol=0.03, max_steps=20),
    ]  # fmt: skip
    return PhaseMachine(phases)


TASK = TaskSpec(
    name="threading_d1",
    title="Threading D1",
    instruction="pick up the needle and thread it through the ring",
    horizon=500,
    relevant_prefixes=("needle_", "tripod_"),
    keepout_bodies=("needle_root", "tripod_root"),
    env_factory=_threading_env,
    expert_factory=_threading_expert,
    init_distribution=(
        f"tripod x in [{TRIPOD_X[0]:.2f}, {TRIPOD_X[1]:.2f}], y +-{TRIPOD_Y[1]:.2f} m, yaw uniform; "
        f"needle x in [{NEEDLE_X[0]:.2f}, {NEEDLE_X[1]:.2f}], y +-{NEEDLE_Y[1]:.2f} m, yaw uniform (non-overlapping)"
    ),
)

"""Coffee Preparation D1: mug onto the machine's tray, open the drawer, pod from the drawer into the
machine, close the lid.

The scene (our own, from MuJoCo primitives) has three things on the table:

* a coffee *station*: the Coffee task's machine (the same pod holder, column and hinged lid, built with
  :data:`afp.sim.envs.COFFEE`'s dimensions) plus a drip tray on the column's +x side with a spout above
  it, all one body tree, so the tray stays where the machine is;
* the drawer cabinet of :mod:`afp.sim.props_drawer_mug` (lower drawer walls, see below) with the pod
  lying in its closed drawer;
* a mug (the "classic" mug of the Mug Cleanup set) on the table.

The expert does MimicGen's sub-goals in MimicGen's order: put the mug on the tray, hook and pull the
drawer open, pick the pod out of the drawer and drop it into the holder, push the lid shut along its arc.
The drawer stays open (MimicGen's task does not close it either).

Why the drawer's walls are lower here: the pod (0.04 m tall) is grasped with the fingers along the
drawer front, where the 0.21 m long hand reaches past the drawer's sides; the hand's underside is only
~0.01 m above the pod's top, so the side walls have to stay below that.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from afp.sim.taskspec import TaskSpec, base_kwargs

CABINET_X, CABINET_Y = (0.14, 0.18), (-0.20, -0.16)  # cabinet centre from the table centre (m); yaw fixed
STATION_X, STATION_Y = (-0.10, -0.04), (0.16, 0.20)  # pod holder centre; yaw fixed (column on +y)
MUG_X, MUG_Y = (-0.16, -0.08), (-0.16, 0.0)  # yaw uniform
POD_IN_DRAWER_X, POD_IN_DRAWER_Y = (-0.04, 0.03), (-0.01, 0.035)  # in the drawer's frame (floor centre)
DRAWER_WALL_HALF_HEIGHT = 0.015
MUG_VARIANT = "classic"
TRAY = {"half": (0.045, 0.045, 0.003), "gap": 0.075, "spout_half": (0.008, 0.012, 0.008), "spout_below_top": 0.014}
TRAY_RGBA, SPOUT_RGBA = (0.3, 0.3, 0.32, 1.0), (0.6, 0.6, 0.62, 1.0)
MUG_LIFT, MUG_CARRY = 0.07, 0.15  # lift off the table, then carry this high over the tray
GRASP_BELOW_TOP = 0.015
POD_LIFT, POD_CARRY = 0.13, 0.12  # lift out of the drawer (clears its front); carry height over the holder (clears the lid)


def _station_offsets() -> dict[str, float]:
    from afp.sim.envs import COFFEE

    h = COFFEE["holder"]
    cx, cy, cz = COFFEE["column_half"]
    holder_half_h = h["floor_half_height"] + h["wall_half_height"]
    column_y = h["outer_half"] + cy + 0.004
    return {
        "holder_half_h": holder_half_h,
        "column_y": column_y,
        "column_face_x": cx,  # the column's +x face, relative to the holder centre
        "column_top": 2 * cz - holder_half_h,  # above the holder centre
        "tray_x": cx + TRAY["gap"],
        "tray_top": -holder_half_h + 2 * TRAY["half"][2],  # above the holder centre
    }


def coffee_station_object(name: str = "coffee_machine"):
    """The Coffee task's machine (same geometry and lid hinge) with a drip tray and a spout on the column."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.objects import BoxObject, CompositeBodyObject
    from robosuite.utils.mjcf_utils import array_to_string

    from afp.sim.envs import COFFEE, socket_object

    o = _station_offsets()
    h = COFFEE["holder"]
    holder = socket_object("holder", rgba=(0.15, 0.15, 0.15, 1), density=4000.0, **h)
    lx, ly, lz = COFFEE["lid_half"]
    lid = BoxObject(name="lid", size=[lx, ly, lz], rgba=[0.75, 0.1, 0.1, 1], density=400.0)
    cx, cy, cz = COFFEE["column_half"]
    column = BoxObject(name="column", size=[cx, cy, cz], rgba=[0.85, 0.85, 0.8, 1], density=4000.0)
    tray = BoxObject(name="tray", size=list(TRAY["half"]), rgba=list(TRAY_RGBA), density=4000.0)
    spout = BoxObject(name="spout", size=list(TRAY["spout_half"]), rgba=list(SPOUT_RGBA), density=1000.0)
    hinge = {
        "name": "lid_hinge", "type": "hinge", "axis": "1 0 0", "pos": array_to_string([0.0, -ly, -lz]),
        "limited": "true", "range": "0 1.6", "frictionloss": "0.05", "damping": "0.01",
    }  # fmt: skip
    sx, sy, sz = TRAY["spout_half"]
    locations = [
        np.zeros(3),
        np.array([0.0, o["column_y"], cz - o["holder_half_h"]]),
        np.array([0.0, 0.0, o["holder_half_h"] + lz + 0.001]),
        np.array([o["tray_x"], o["column_y"], -o["holder_half_h"] + TRAY["half"][2]]),
        np.array([cx + sx, o["column_y"], o["column_top"] - TRAY["spout_below_top"]]),
    ]
    return CompositeBodyObject(
        name=name, objects=[holder, column, lid, tray, spout], object_locations=locations,
        object_quats=[None] * 5, object_parents=[None] * 5, body_joints={lid.root_body: [hinge]},
    )  # fmt: skip


@lru_cache(maxsize=None)
def coffee_preparation_class() -> type:
    """The Coffee Preparation environment class (robosuite's Stack, rebuilt with our station, cabinet, mug, pod)."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.objects import CylinderObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.placement_samplers import SequentialCompositeSampler, UniformRandomSampler

    from afp.sim.envs import COFFEE, robot_on_table, table_top_class, uniform_sampler
    from afp.sim.experts import Sim
    from afp.sim.props_drawer_mug import (
        DRAWER,
        MUG_VARIANTS,
        cabinet_point,
        drawer_cabinet_object,
        drawer_opening,
        mug_object,
    )

    mug_variant = next(v for v in MUG_VARIANTS if v.name == MUG_VARIANT)
    o = _station_offsets()

    def sampler(name, objs, xr, yr, table, rotation, check):
        return UniformRandomSampler(
            name=name, mujoco_objects=objs, x_range=list(xr), y_range=list(yr), rotation=rotation, rotation_axis="z",
            ensure_object_boundary_in_range=False, ensure_valid_placement=check, reference_pos=table, z_offset=0.002,
        )  # fmt: skip

    class CoffeePreparation(table_top_class()):
        def _load_model(self) -> None:
            arena = robot_on_table(self)
            self.machine = coffee_station_object("coffee_machine")
            self.cabinet = drawer_cabinet_object("cabinet", side_wall_half_height=DRAWER_WALL_HALF_HEIGHT)
            self.mug_variant = mug_variant
            self.mug = mug_object("mug", mug_variant)
            r, hh = COFFEE["pod"]
            self.pod = CylinderObject(name="pod", size=[r, hh], rgba=[0.55, 0.35, 0.15, 1], density=300.0, friction=[1.5, 0.005, 0.0001])
            if self.placement_initializer is None:
                # The boxes are disjoint by construction (robosuite's radius test would count the drawer's
                # travel and the station's tray and reject most of them); the pod is set in the drawer.
                s = SequentialCompositeSampler(name="ObjectSampler")
                s.append_sampler(uniform_sampler("CabinetSampler", [self.cabinet], CABINET_X, CABINET_Y, self.table_offset, rotation=0.0))
                s.append_sampler(sampler("StationSampler", [self.machine], STATION_X, STATION_Y, self.table_offset, 0.0, False))
                s.append_sampler(sampler("MugSampler", [self.mug], MUG_X, MUG_Y, self.table_offset, None, False))
                self.placement_initializer = s
            else:
                self.placement_initializer.reset()
                self.placement_initializer.add_objects_to_sampler("CabinetSampler", self.cabinet)
                self.placement_initializer.add_objects_to_sampler("StationSampler", self.machine)
                self.placement_initializer.add_objects_to_sampler("MugSampler", self.mug)
            objects = [self.cabinet, self.machine, self.mug, self.pod]
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r_.robot_model for r_ in self.robots], mujoco_objects=objects)

        def _setup_references(self) -> None:
            super()._setup_references()
            self.machine_body_id = self.sim.model.body_name2id(self.machine.root_body)
            self.pod_body_id = self.sim.model.body_name2id(self.pod.root_body)
            self.mug_body_id = self.sim.model.body_name2id(self.mug.root_body)
            self.lid_joint = "coffee_machine_lid_hinge"
            self.drawer_joint = "cabinet_drawer_slide"

        def _reset_internal(self) -> None:
            super()._reset_internal()
            self.sim.data.set_joint_qpos(self.lid_joint, COFFEE["lid_open"])
            self.sim.data.set_joint_qpos(self.drawer_joint, 0.0)
            self.sim.forward()
            # the pod lies in the closed drawer, at a seeded spot of the part that opening exposes
            px = self.rng.uniform(*POD_IN_DRAWER_X)
            py = self.rng.uniform(*POD_IN_DRAWER_Y)
            local = np.array([px, DRAWER["drawer_y"] + py, DRAWER["floor_top"] + COFFEE["pod"][1] + 0.001])
            pos = cabinet_point(Sim(self), local)
            yaw = self.rng.uniform(-np.pi, np.pi)
            self.sim.data.set_joint_qpos(self.pod.joints[0], np.concatenate([pos, [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]]))
            self.sim.forward()

        @property
        def lid_angle(self) -> float:
            return float(self.sim.data.get_joint_qpos(self.lid_joint))

        @property
        def drawer_opening(self) -> float:
            return drawer_opening(Sim(self))

        def tray_centre(self) -> np.ndarray:
            rot = self.sim.data.body_xmat[self.machine_body_id].reshape(3, 3)
            return self.sim.data.body_xpos[self.machine_body_id] + rot @ np.array([o["tray_x"], o["column_y"], o["tray_top"]])

        def mug_on_tray(self) -> bool:
            """Upright, its centre over the tray and its bottom on the tray's top."""
            mug = self.sim.data.body_xpos[self.mug_body_id]
            up = self.sim.data.body_xmat[self.mug_body_id].reshape(3, 3)[2, 2]
            tray = self.tray_centre()
            over = np.linalg.norm(mug[:2] - tray[:2]) < 0.03
            resting = abs(mug[2] - mug_variant.half_height - tray[2]) < 0.01
            return bool(over and resting and up > 0.95)

        def pod_in_holder(self) -> bool:
            holder = self.sim.data.body_xpos[self.machine_body_id]
            pod = self.sim.data.body_xpos[self.pod_body_id]
            return bool(np.linalg.norm(pod[:2] - holder[:2]) < 0.012 and pod[2] < holder[2] + 0.01)

        def _check_success(self) -> bool:
            gripper = self.robots[0].gripper["right"]
            released = not self._check_grasp(gripper=gripper, object_geoms=self.pod) and not self._check_grasp(gripper=gripper, object_geoms=self.mug)
            return bool(self.mug_on_tray() and self.pod_in_holder() and self.lid_angle < 0.08 and released)

    return CoffeePreparation


def _env():
    return coffee_preparation_class(), base_kwargs()


# -- expert --------------------------------------------------------------------------------------------
def _fingers_along(world_yaw: float):
    from afp.sim.props_drawer_mug import wrist_safe_yaw

    return lambda s: wrist_safe_yaw(s, world_yaw - (s.finger_axis_yaw - s.eef_yaw))


def _mug_to_tray(first_index: int) -> list:
    """Mug across its body (fingers at right angles to the handle), onto the tray with the fingers along y.

    Fingers along y keep the hand's long side parallel to the column's face; the handle then points
    along +-x and the footprint is centred on the tray.
    """
    from afp.sim.experts import carry, pick_and_place
    from afp.sim.props_drawer_mug import wrist_safe_yaw

    mug = "mug_root"
    centre = lambda s: s.body_pos(mug)  # noqa: E731
    v = lambda s: s.env.mug_variant  # noqa: E731
    grasp = lambda s: centre(s) + np.array([0.0, 0.0, v(s).half_height - GRASP_BELOW_TOP])  # noqa: E731
    pick_yaw = lambda s: wrist_safe_yaw(s, s.body_yaw(mug) + np.pi / 2 - (s.finger_axis_yaw - s.eef_yaw))  # noqa: E731

    def goal(s) -> np.ndarray:
        p = s.env.tray_centre() + np.array([0.0, 0.0, v(s).half_height + 0.004])
        yaw = s.body_yaw(mug)
        p[:2] -= 0.5 * v(s).handle_reach * np.array([np.cos(yaw), np.sin(yaw)])
        return p

    phases = pick_and_place(grasp, centre, goal, grasp_yaw=pick_yaw, place_yaw=_fingers_along(np.pi / 2), lift=MUG_LIFT, first_index=first_index)
    for p in phases:
        if p.name == "transport":
            p.target = carry(centre, lambda s: goal(s) + np.array([0.0, 0.0, MUG_CARRY]))
    return phases


def _pod_to_holder(first_index: int) -> list:
    """Pod out of the open drawer into the holder, fingers along x (along the drawer front, away from the lid).

    The lift goes straight up far enough for the pod to clear the drawer's front plate: a pod that
    brushes it turns about the line between the finger pads and lands tilted, holding the lid open.
    """
    from afp.sim.envs import COFFEE
    from afp.sim.experts import carry, pick_and_place

    h = COFFEE["holder"]
    holder_top = h["floor_half_height"] + h["wall_half_height"]
    pod = lambda s: s.body_pos("pod_main")  # noqa: E731
    drop = lambda s: s.body_pos("coffee_machine_root") + np.array([0.0, 0.0, holder_top + COFFEE["pod"][1] + 0.012])  # noqa: E731
    along_x = _fingers_along(0.0)
    phases = pick_and_place(pod, pod, drop, grasp_yaw=along_x, place_yaw=along_x, lift=POD_LIFT, first_index=first_index)
    for p in phases:
        if p.name == "transport":
            p.target = carry(pod, _rising(pod, lambda s: drop(s) + np.array([0.0, 0.0, POD_CARRY])))
    return phases


def _rising(held, goal, full_within: float = 0.12, slope: float = 0.5):
    """``goal``, but lower while the held object is still far from it (yet never below the lower of
    ``goal`` and where the object is now, so it only climbs or holds its height).

    The drawer's far corner is near the Panda's reach: rising to the carry height there straightens
    the elbow into its limit and the arm stalls. Climbing as the object comes closer keeps it in reach
    and still passes the lid at full height.
    """

    def target(s) -> np.ndarray:
        g, h = goal(s), held(s)
        far = max(0.0, float(np.linalg.norm(g[:2] - h[:2])) - full_within)
        g[2] = max(g[2] - slope * far, min(g[2], float(h[2])))
        return g

    return target


def _expert(sim):
    from afp.sim.envs import close_coffee_lid_phases
    from afp.sim.experts import PhaseMachine
    from afp.sim.props_drawer_mug import open_drawer_phases

    phases = _mug_to_tray(0)
    phases += open_drawer_phases(len(phases))
    phases += _pod_to_holder(len(phases))
    phases += close_coffee_lid_phases(sim.env, len(phases))
    return PhaseMachine(phases)


TASK = TaskSpec(
    name="coffee_preparation_d1",
    title="Coffee Preparation D1",
    instruction="put the mug on the coffee machine, open the drawer, put the pod from the drawer into the machine and close the lid",
    horizon=1000,
    relevant_prefixes=("coffee_machine_", "cabinet_", "mug_", "pod_"),
    # Part by part: a disc around a whole composite (the station with its tray, the cabinet with its
    # sweep box) covers far more table than the parts do and leaves too little room for 5 distractors.
    keepout_bodies=(
        "coffee_machine_holder_root", "coffee_machine_column_main", "coffee_machine_lid_main", "coffee_machine_tray_main",
        "cabinet_housing_root", "cabinet_sweep_root", "mug_root",
    ),  # fmt: skip
    env_factory=_env,
    expert_factory=_expert,
    init_distribution=(
        f"mug x in [{MUG_X[0]}, {MUG_X[1]}], y in [{MUG_Y[0]}, {MUG_Y[1]}] m, yaw uniform; "
        f"machine x in [{STATION_X[0]}, {STATION_X[1]}], y in [{STATION_Y[0]}, {STATION_Y[1]}] m (fixed yaw), lid open 1.5 rad; "
        f"cabinet x in [{CABINET_X[0]}, {CABINET_X[1]}], y in [{CABINET_Y[0]}, {CABINET_Y[1]}] m (fixed yaw), drawer closed; "
        f"pod in the drawer at x in [{POD_IN_DRAWER_X[0]}, {POD_IN_DRAWER_X[1]}], "
        f"y in [{POD_IN_DRAWER_Y[0]}, {POD_IN_DRAWER_Y[1]}] m of its floor, yaw uniform"
    ),
)

"""Mug Cleanup O2: open the drawer, put the mug in it, close the drawer; the mug changes per episode.

The scene (our own, from MuJoCo primitives; see :mod:`afp.sim.props_drawer_mug`): a cabinet whose
drawer opens sideways (towards +y) and a mug on the table. O2 is MimicGen's object variation: each
episode's seed picks one of :data:`~afp.sim.props_drawer_mug.MUG_VARIANTS` (body radius and height,
with or without a handle, colour). A different mug is a different MuJoCo model, so an ID reset whose
seed picks another mug than the one built rebuilds the model (a hard reset, as OOD resets are); ID
resets that keep the mug do not.

The expert hooks the closed fingers behind the drawer's handle bar and pulls, picks the mug across its
body (fingers at right angles to its handle), turns it so the fingers run along the drawer front, lowers
it into the part of the drawer the pull exposed, lets go, and pushes the drawer shut by its handle.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from afp.sim.taskspec import TaskSpec, base_kwargs

CABINET_X, CABINET_Y = (0.16, 0.20), (-0.18, -0.14)  # from the table centre (metres); yaw fixed
MUG_X, MUG_Y = (-0.16, -0.06), (-0.16, 0.22)  # yaw uniform; this box never meets the open drawer's path
RELEASE_ABOVE_FLOOR = 0.012  # the mug leaves the fingers this high over the drawer floor
LIFT, CARRY_HEIGHT = 0.07, 0.14  # mug lift off the table; carry height over the drop point
GRASP_BELOW_TOP = 0.015  # eef this far below the mug's top: the hand stays clear of the cabinet


@lru_cache(maxsize=None)
def mug_cleanup_class() -> type:
    """The Mug Cleanup environment class (robosuite's Stack, rebuilt with our cabinet and mug)."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.placement_samplers import SequentialCompositeSampler, UniformRandomSampler

    from afp.sim.envs import robot_on_table, table_top_class, uniform_sampler
    from afp.sim.experts import Sim
    from afp.sim.props_drawer_mug import (
        CABINET,
        DRAWER,
        MUG_VARIANTS,
        drawer_cabinet_object,
        drawer_opening,
        mug_object,
        mug_variant_for_seed,
        point_in_drawer,
    )

    class MugCleanup(table_top_class()):
        def _load_model(self) -> None:
            arena = robot_on_table(self)
            self.mug_variant_index = mug_variant_for_seed(getattr(self, "_afp_seed", 0))
            self.mug_variant = MUG_VARIANTS[self.mug_variant_index]
            self.cabinet = drawer_cabinet_object("cabinet")
            self.mug = mug_object("mug", self.mug_variant)
            if self.placement_initializer is None:
                s = SequentialCompositeSampler(name="ObjectSampler")
                s.append_sampler(uniform_sampler("CabinetSampler", [self.cabinet], CABINET_X, CABINET_Y, self.table_offset, rotation=0.0))
                # The mug's box is disjoint from the cabinet's and from the open drawer's path by
                # construction; robosuite's overlap test would use the cabinet's bounding radius (which
                # counts the drawer's travel) and reject most of the box, so it is off here.
                s.append_sampler(
                    UniformRandomSampler(
                        name="MugSampler", mujoco_objects=[self.mug], x_range=list(MUG_X), y_range=list(MUG_Y),
                        rotation=None, rotation_axis="z", ensure_object_boundary_in_range=False,
                        ensure_valid_placement=False, reference_pos=self.table_offset, z_offset=0.002,
                    )
                )  # fmt: skip
                self.placement_initializer = s
            else:
                self.placement_initializer.reset()
                self.placement_initializer.add_objects_to_sampler("CabinetSampler", self.cabinet)
                self.placement_initializer.add_objects_to_sampler("MugSampler", self.mug)
            objects = [self.cabinet, self.mug]
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=objects)

        def reset(self):
            # O2: the seed picks the mug; another mug than the built one needs a new model.
            wanted = mug_variant_for_seed(getattr(self, "_afp_seed", 0))
            before = self.hard_reset
            if wanted != getattr(self, "mug_variant_index", wanted):
                self.hard_reset = True
            try:
                return super().reset()
            finally:
                self.hard_reset = before

        def _setup_references(self) -> None:
            super()._setup_references()
            self.cabinet_body_id = self.sim.model.body_name2id(self.cabinet.root_body)
            self.mug_body_id = self.sim.model.body_name2id(self.mug.root_body)
            self.drawer_joint = "cabinet_drawer_slide"

        def _reset_internal(self) -> None:
            super()._reset_internal()
            self.sim.data.set_joint_qpos(self.drawer_joint, 0.0)
            self.sim.forward()

        @property
        def drawer_opening(self) -> float:
            return drawer_opening(Sim(self))

        def mug_in_drawer(self) -> bool:
            """The mug's centre lies inside the drawer's walls, between its floor and the cabinet's top."""
            v = self.mug_variant
            local = point_in_drawer(Sim(self), self.sim.data.body_xpos[self.mug_body_id])
            inside_x = abs(local[0]) < DRAWER["interior_half_x"] - 0.5 * v.radius
            back, front = DRAWER["interior_back"] - DRAWER["drawer_y"], DRAWER["front_inner"] - DRAWER["drawer_y"]
            inside_y = back + 0.5 * v.radius < local[1] < front - 0.5 * v.radius
            inside_z = 0.0 < local[2] < DRAWER["ceiling"] - DRAWER["floor_top"]
            return bool(inside_x and inside_y and inside_z)

        def _check_success(self) -> bool:
            gripper = self.robots[0].gripper["right"]
            closed = self.drawer_opening < CABINET["closed_below"]
            released = not self._check_grasp(gripper=gripper, object_geoms=self.mug)
            return bool(closed and self.mug_in_drawer() and released)

    return MugCleanup


def _env():
    return mug_cleanup_class(), base_kwargs()


def mug_pick_yaw(mug: str = "mug_root", cabinet: str = "cabinet"):
    """Eef yaw for grasping the mug across its body: fingers at right angles to its handle.

    A mug without a handle is grasped with the fingers already along the drawer front (no turn later).
    """
    from afp.sim.props_drawer_mug import fingers_along_cabinet_x, wrist_safe_yaw

    def choose(s) -> float:
        env = s.env
        if not env.mug_variant.handle:
            return fingers_along_cabinet_x(s, cabinet)
        finger = s.body_yaw(mug) + np.pi / 2
        return wrist_safe_yaw(s, finger - (s.finger_axis_yaw - s.eef_yaw))

    return choose


def mug_into_drawer_phases(first_index: int, cabinet: str = "cabinet", mug: str = "mug_root") -> list:
    """Pick the mug and put it upright into the open drawer's exposed part (its handle along the slide)."""
    from afp.sim.experts import carry, pick_and_place
    from afp.sim.props_drawer_mug import drop_point_in_drawer, fingers_along_cabinet_x

    def variant(s):
        return s.env.mug_variant

    centre = lambda s: s.body_pos(mug)  # noqa: E731
    grasp = lambda s: centre(s) + np.array([0.0, 0.0, variant(s).half_height - GRASP_BELOW_TOP])  # noqa: E731

    def goal(s) -> np.ndarray:
        v = variant(s)
        p = drop_point_in_drawer(s, cabinet) + np.array([0.0, 0.0, v.half_height + RELEASE_ABOVE_FLOOR])
        if v.handle:  # centre the mug's footprint (body + handle), whose handle points along +-y by now
            yaw = s.body_yaw(mug)
            p[1] -= 0.5 * v.handle_reach * np.sin(yaw)
            p[0] -= 0.5 * v.handle_reach * np.cos(yaw)
        return p

    phases = pick_and_place(
        grasp, centre, goal, grasp_yaw=mug_pick_yaw(mug, cabinet), place_yaw=lambda s: fingers_along_cabinet_x(s, cabinet),
        lift=LIFT, release_above=0.0, first_index=first_index,
    )  # fmt: skip
    # Carry the mug higher than it was lifted: a tall lift right in front of the robot's base folds the
    # Panda's elbow into its joint limit, while the drawer's front (0.07 m over the cabinet's centre)
    # needs the mug's bottom well above it. Moving out and up at once keeps the elbow in range.
    for p in phases:
        if p.name == "transport":
            p.target = carry(centre, lambda s: goal(s) + np.array([0.0, 0.0, CARRY_HEIGHT]))
    return phases


def _expert(sim):
    from afp.sim.experts import PhaseMachine
    from afp.sim.props_drawer_mug import close_drawer_phases, open_drawer_phases

    phases = open_drawer_phases(0)
    phases += mug_into_drawer_phases(len(phases))
    phases += close_drawer_phases(len(phases))
    return PhaseMachine(phases)


TASK = TaskSpec(
    name="mug_cleanup_o2",
    title="Mug Cleanup O2",
    instruction="open the drawer, put the mug in the drawer and close the drawer",
    horizon=700,
    relevant_prefixes=("cabinet_", "mug_"),
    keepout_bodies=("cabinet_root", "cabinet_sweep_root", "mug_root"),
    env_factory=_env,
    expert_factory=_expert,
    init_distribution=(
        f"O2: the mug is one of 6 variants (radius 0.024-0.030 m, height 0.058-0.090 m, 4 with a handle, 6 colours), "
        f"chosen per seed; mug x in [{MUG_X[0]}, {MUG_X[1]}], y in [{MUG_Y[0]}, {MUG_Y[1]}] m, yaw uniform; "
        f"cabinet x in [{CABINET_X[0]}, {CABINET_X[1]}], y in [{CABINET_Y[0]}, {CABINET_Y[1]}] m (fixed yaw); drawer closed"
    ),
)

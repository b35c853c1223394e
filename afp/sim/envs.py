"""robosuite environments with afp's scene control mixed in, plus the task environments afp adds.

:func:`scene_env_class` wraps any robosuite manipulation env class so that

* every reset is a function of an episode seed (task layout via ``env.rng`` and its samplers, robot
  start noise, OOD distractors), set with :meth:`AfpSceneMixin.afp_prepare` before ``env.reset()``;
* OOD resets add the seed's distractors and rebuild the model (a hard reset), ID resets do not;
* the task's relevant bodies are known, for masks (:mod:`afp.sim.masks`) and distractor keep-outs.

robosuite is imported inside functions: this module is imported only by code that simulates.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Sequence

import numpy as np

from afp.sim.backend import import_robosuite
from afp.sim.scene import (
    DistractorPlan,
    build_distractor,
    check_setting,
    footprint_radius,
    has_distractors,
    plan_distractors,
    reseed_samplers,
    sample_distractor_poses,
    scene_rng,
    task_keepouts,
    texture_library,
)

MODEL_BUILD_SEED = 12345  # the generator robosuite's model building draws from (object sizes): fixed for every scene


class AfpSceneMixin:
    """Seeded ID/OOD scenes for a robosuite env. Put it first in the bases (it calls ``super()``)."""

    afp_keepout_bodies: tuple[str, ...] = ()
    afp_exclude_distractors: tuple[str, ...] = ()

    def __init__(self, *args, **kwargs) -> None:
        self._afp_seed = 0
        self._afp_setting = "id"
        self._afp_plan = DistractorPlan()
        self._afp_built_plan: DistractorPlan | None = None
        self._afp_distractors: list = []
        super().__init__(*args, **kwargs)

    # -- public ---------------------------------------------------------------------------------------
    def afp_prepare(self, seed: int, setting: str) -> None:
        """Fix the next ``reset()``'s scene: layout, robot noise and (OOD) distractors from ``seed``."""
        setting = check_setting(setting)
        self._afp_seed = int(seed)
        self._afp_setting = setting
        if has_distractors(setting):
            self._afp_plan = plan_distractors(seed, exclude=self.afp_exclude_distractors, textures=texture_library())
        else:
            self._afp_plan = DistractorPlan()
        self.hard_reset = self._afp_plan != self._afp_built_plan
        self.rng = scene_rng(seed, 0)
        reseed_samplers(getattr(self, "placement_initializer", None), self.rng)

    def afp_reset(self, seed: int, setting: str) -> dict:
        self.afp_prepare(seed, setting)
        return self.reset()

    @property
    def afp_distractor_names(self) -> list[str]:
        return [d.name for d in self._afp_distractors]

    @property
    def afp_distractor_classes(self) -> list[str]:
        return [s.cls for s in self._afp_built_plan.items] if self._afp_built_plan else []

    # -- robosuite hooks ------------------------------------------------------------------------------
    def _load_model(self) -> None:
        # Building the model may draw from env.rng (Lift draws its cube's size). Give the build a fixed
        # generator, then restore the episode's layout generator, so a layout never depends on whether
        # this reset rebuilt the model (OOD, or the first ID reset after OOD) or not.
        self.rng = np.random.default_rng(MODEL_BUILD_SEED)
        super()._load_model()
        self.rng = scene_rng(self._afp_seed, 0)
        self._afp_distractors = [build_distractor(s) for s in self._afp_plan.items]
        if self._afp_distractors:
            self.model.merge_objects(self._afp_distractors)
        self._afp_built_plan = self._afp_plan
        reseed_samplers(getattr(self, "placement_initializer", None), self.rng)

    def _reset_internal(self) -> None:
        super()._reset_internal()
        if self._afp_distractors:
            self._place_distractors()

    def _place_distractors(self) -> None:
        sim = self.sim
        sim.forward()
        model, data = sim.model._model, sim.data._data
        eef = data.site_xpos[self.robots[0].eef_site_id["right"]]
        keepouts = task_keepouts(model, data, self.afp_keepout_bodies, eef[:2])
        radii = [footprint_radius(model, data, model.body(d.root_body).id) for d in self._afp_distractors]
        table = np.asarray(self.table_offset, float)
        half = np.asarray(self.table_full_size[:2], float) / 2 * 0.95
        poses = sample_distractor_poses(self._afp_seed, radii, keepouts, table_xy=(table[0], table[1]), half_extent=(half[0], half[1]))
        for obj, (x, y, yaw) in zip(self._afp_distractors, poses):
            z = table[2] - float(obj.bottom_offset[2]) + 0.004
            quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            sim.data.set_joint_qpos(obj.joints[0], np.concatenate([[x, y, z], quat]))
        sim.forward()


@lru_cache(maxsize=None)
def scene_env_class(base: type) -> type:
    """``base`` with :class:`AfpSceneMixin` mixed in (cached, so each base gets one class)."""
    return type(f"Afp{base.__name__}", (AfpSceneMixin, base), {})


def uniform_sampler(name: str, objects: Sequence, x_range, y_range, reference_pos, *, rotation=None, z_offset: float = 0.01):
    """A robosuite UniformRandomSampler (its rng is re-pointed per episode by :func:`reseed_samplers`)."""
    import_robosuite()
    from robosuite.utils.placement_samplers import UniformRandomSampler

    return UniformRandomSampler(
        name=name,
        mujoco_objects=list(objects) if objects else None,
        x_range=list(x_range),
        y_range=list(y_range),
        rotation=rotation,
        rotation_axis="z",
        ensure_object_boundary_in_range=False,
        ensure_valid_placement=True,
        reference_pos=reference_pos,
        z_offset=z_offset,
    )


def place_uniformly(env, objects: list, x_range: list[float], y_range: list[float]) -> None:
    """Give ``env`` a placement initializer over ``objects``: one passed to the env is reset and gets them,
    otherwise a :func:`uniform_sampler` over ``x_range`` x ``y_range`` around the table centre."""
    if env.placement_initializer is not None:
        env.placement_initializer.reset()
        env.placement_initializer.add_objects(objects)
    else:
        env.placement_initializer = uniform_sampler("ObjectSampler", objects, x_range, y_range, env.table_offset)


def robot_on_table(env):
    """Load the robot, put its base at the table's edge and return the table arena.

    The first half of every robosuite table-top ``_load_model``; calling ``Stack._load_model`` itself would
    also add Stack's two cubes, which afp's own scenes do not want. ``env`` must be a Stack subclass.
    """
    from robosuite.environments.manipulation.stack import Stack
    from robosuite.models.arenas import TableArena

    super(Stack, env)._load_model()
    xpos = env.robots[0].robot_model.base_xpos_offset["table"](env.table_full_size[0])
    env.robots[0].robot_model.set_base_xpos(xpos)
    arena = TableArena(table_full_size=env.table_full_size, table_friction=env.table_friction, table_offset=env.table_offset)
    arena.set_origin([0, 0, 0])
    return arena


@lru_cache(maxsize=None)
def table_top_class() -> type:
    """robosuite's Stack without its cubes: the base class of every scene afp builds from primitives.

    Stack brings the robot, the table and the episode bookkeeping; its cube references, observables and
    dense reward are skipped (afp reads state from the simulator directly, and the reward is the sparse
    success). Subclasses build their objects in ``_load_model`` (starting with :func:`robot_on_table`)
    and define ``_check_success``.
    """
    import_robosuite()
    from robosuite.environments.manipulation.stack import Stack

    class TableTop(Stack):
        def _setup_references(self) -> None:
            super(Stack, self)._setup_references()

        def _setup_observables(self):
            return super(Stack, self)._setup_observables()

        def visualize(self, vis_settings):
            super(Stack, self).visualize(vis_settings=vis_settings)

        def reward(self, action=None) -> float:
            return float(self._check_success())

    return TableTop


@lru_cache(maxsize=None)
def stack_three_class() -> type:
    """Stack Three: robosuite's Stack with a third cube; stack B <- A <- C (bottom to top)."""
    import_robosuite()
    from robosuite.environments.manipulation.stack import Stack
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.mjcf_utils import CustomMaterial

    class StackThree(Stack):
        def _load_model(self) -> None:
            # Stack._load_model builds a two-cube task; start from the robot-only base instead.
            arena = robot_on_table(self)
            tex = {"type": "cube"}
            mat = {"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"}
            cubes = []
            for name, half, rgba, texture in (
                ("cubeA", 0.02, [1, 0, 0, 1], "WoodRed"),
                ("cubeB", 0.025, [0, 1, 0, 1], "WoodGreen"),
                ("cubeC", 0.02, [0, 0, 1, 1], "WoodBlue"),
            ):
                material = CustomMaterial(texture=texture, tex_name=f"{name}_tex", mat_name=f"{name}_mat", tex_attrib=tex, mat_attrib=mat)
                cubes.append(BoxObject(name=name, size_min=[half] * 3, size_max=[half] * 3, rgba=rgba, material=material))
            self.cubeA, self.cubeB, self.cubeC = cubes
            place_uniformly(self, cubes, [-0.10, 0.10], [-0.10, 0.10])
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=cubes)

        def _setup_references(self) -> None:
            super()._setup_references()
            self.cubeC_body_id = self.sim.model.body_name2id(self.cubeC.root_body)

        def _setup_observables(self):
            # Stack's observables reference cubeA/cubeB only; afp reads state from the sim directly.
            return super()._setup_observables()

        def _check_success(self) -> bool:
            pa = self.sim.data.body_xpos[self.cubeA_body_id]
            pb = self.sim.data.body_xpos[self.cubeB_body_id]
            pc = self.sim.data.body_xpos[self.cubeC_body_id]
            gripper = self.robots[0].gripper["right"]
            a_on_b = self.check_contact(self.cubeA, self.cubeB) and pa[2] > pb[2] + 0.03 and np.linalg.norm(pa[:2] - pb[:2]) < 0.03
            c_on_a = self.check_contact(self.cubeC, self.cubeA) and pc[2] > pa[2] + 0.03 and np.linalg.norm(pc[:2] - pa[:2]) < 0.03
            released = not self._check_grasp(gripper=gripper, object_geoms=self.cubeC) and not self._check_grasp(gripper=gripper, object_geoms=self.cubeA)
            return bool(a_on_b and c_on_a and released)

    return StackThree


def socket_object(name: str, outer_half: float, floor_half_height: float, wall_half: float, wall_half_height: float, rgba, density: float):
    """A square block with a square socket on top (floor plate + four walls), from MuJoCo boxes."""
    import_robosuite()
    from robosuite.models.objects import CompositeObject

    total_h = floor_half_height + wall_half_height
    floor_z = -total_h + floor_half_height
    wall_z = -total_h + 2 * floor_half_height + wall_half_height
    c = outer_half - wall_half
    sizes = [[outer_half, outer_half, floor_half_height]]
    locs = [[0.0, 0.0, floor_z]]
    for sx, sy, size in (
        (c, 0.0, [wall_half, outer_half, wall_half_height]),
        (-c, 0.0, [wall_half, outer_half, wall_half_height]),
        (0.0, c, [outer_half - 2 * wall_half, wall_half, wall_half_height]),
        (0.0, -c, [outer_half - 2 * wall_half, wall_half, wall_half_height]),
    ):
        sizes.append(size)
        locs.append([sx, sy, wall_z])
    return CompositeObject(
        name=name, total_size=[outer_half, outer_half, total_h], geom_types=["box"] * 5, geom_sizes=sizes,
        geom_locations=locs, locations_relative_to_center=True, obj_types="all", rgba=list(rgba), density=density,
        geom_frictions=[(1.0, 0.005, 0.0001)] * 5,
    )  # fmt: skip


# Three Piece Assembly geometry (metres, half sizes). Clearances: piece1 in the base 6 mm a side, piece2 in piece1 5 mm.
ASSEMBLY = {
    "base": dict(outer_half=0.045, floor_half_height=0.005, wall_half=0.005, wall_half_height=0.015),
    "piece1": dict(outer_half=0.029, floor_half_height=0.012, wall_half=0.004, wall_half_height=0.008),
    "piece2_half": (0.016, 0.016, 0.015),
}


@lru_cache(maxsize=None)
def three_piece_assembly_class() -> type:
    """Three Piece Assembly: put piece 1 into the base's socket, then piece 2 into piece 1's socket.

    Our own scene from primitives (MimicGen's is not usable here): a heavy base with a square socket,
    a block with a smaller socket on top, and a small block; all three placed at random (D1-style).
    """
    import_robosuite()
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask

    class ThreePieceAssembly(table_top_class()):
        def _load_model(self) -> None:
            arena = robot_on_table(self)
            self.base = socket_object("assembly_base", rgba=(0.35, 0.35, 0.4, 1), density=3000.0, **ASSEMBLY["base"])
            self.piece1 = socket_object("piece1", rgba=(0.9, 0.55, 0.1, 1), density=300.0, **ASSEMBLY["piece1"])
            h = ASSEMBLY["piece2_half"]
            self.piece2 = BoxObject(name="piece2", size_min=list(h), size_max=list(h), rgba=[0.2, 0.5, 0.9, 1], density=300.0)
            objects = [self.base, self.piece1, self.piece2]
            place_uniformly(self, objects, [-0.12, 0.12], [-0.14, 0.14])
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=objects)

        def _setup_references(self) -> None:
            super()._setup_references()
            self.part_body_ids = {o.name: self.sim.model.body_name2id(o.root_body) for o in (self.base, self.piece1, self.piece2)}

        def _check_success(self) -> bool:
            pos = {k: self.sim.data.body_xpos[i] for k, i in self.part_body_ids.items()}
            b, p1, p2 = pos["assembly_base"], pos["piece1"], pos["piece2"]
            in_base = np.linalg.norm(p1[:2] - b[:2]) < 0.012 and b[2] < p1[2] < b[2] + 0.02
            in_p1 = np.linalg.norm(p2[:2] - p1[:2]) < 0.01 and p1[2] < p2[2] < p1[2] + 0.028
            gripper = self.robots[0].gripper["right"]
            released = not self._check_grasp(gripper=gripper, object_geoms=self.piece2) and not self._check_grasp(gripper=gripper, object_geoms=self.piece1)
            return bool(in_base and in_p1 and released)

    return ThreePieceAssembly


# Coffee geometry (metres, half sizes): a square pod holder, the machine's column on its +y side (so the
# front camera sees into the holder) and a lid hinged along the holder's -y edge, opening upwards; the
# open lid's top face looks away from the column, which leaves room to push it shut from behind.
COFFEE = {
    "holder": dict(outer_half=0.04, floor_half_height=0.004, wall_half=0.006, wall_half_height=0.022),
    "lid_half": (0.04, 0.04, 0.005),
    "column_half": (0.05, 0.03, 0.07),
    "pod": (0.02, 0.02),  # radius, half height
    "lid_open": 1.5,  # rad from closed: nearly upright, clear of the holder opening
}


def coffee_machine_object(name: str = "coffee_machine"):
    """Pod holder (a square socket), a column on its +y side and a lid on a hinge along its -y edge.

    The lid's hinge angle is 0 when closed (flat on the holder) and grows as it opens; a little joint
    friction holds it wherever it is left, so an open lid stays open until pushed down.
    """
    import_robosuite()
    from robosuite.models.objects import BoxObject, CompositeBodyObject
    from robosuite.utils.mjcf_utils import array_to_string

    h = COFFEE["holder"]
    holder_half_h = h["floor_half_height"] + h["wall_half_height"]
    holder = socket_object("holder", rgba=(0.15, 0.15, 0.15, 1), density=4000.0, **h)
    lx, ly, lz = COFFEE["lid_half"]
    lid = BoxObject(name="lid", size=[lx, ly, lz], rgba=[0.75, 0.1, 0.1, 1], density=400.0)
    cx, cy, cz = COFFEE["column_half"]
    column = BoxObject(name="column", size=[cx, cy, cz], rgba=[0.85, 0.85, 0.8, 1], density=4000.0)
    hinge = {
        "name": "lid_hinge", "type": "hinge", "axis": "1 0 0", "pos": array_to_string([0.0, -ly, -lz]),
        "limited": "true", "range": "0 1.6", "frictionloss": "0.05", "damping": "0.01",
    }  # fmt: skip
    return CompositeBodyObject(
        name=name,
        objects=[holder, column, lid],
        object_locations=[np.zeros(3), np.array([0.0, h["outer_half"] + cy + 0.004, cz - holder_half_h]), np.array([0.0, 0.0, holder_half_h + lz + 0.001])],
        object_quats=[None, None, None],
        object_parents=[None, None, None],
        body_joints={lid.root_body: [hinge]},
    )


def close_coffee_lid_phases(env, first_index: int, retreat: str = "lid_retreat") -> list:
    """Expert phases that push the coffee machine's open lid shut along its arc from behind, then back off.

    Shared by every task with :func:`coffee_machine_object` (Coffee D1, Coffee Preparation D1): the targets
    follow the lid's current angle, so a push that stalls is retried from ``first_index`` (the first of these
    phases). ``retreat`` names the last phase.
    """
    from afp.sim.experts import CLOSE, Phase

    h = COFFEE["holder"]
    holder_top = h["floor_half_height"] + h["wall_half_height"]
    _, ly, _ = COFFEE["lid_half"]
    length = 2 * ly

    def lid_point(s, lead: float, along: float, off: float) -> np.ndarray:
        bid = s.model.body("coffee_machine_root").id
        rot = s.data.xmat[bid].reshape(3, 3)
        hinge = s.data.xpos[bid] + rot @ np.array([0.0, -ly, holder_top + 0.001])
        phi = max(env.lid_angle - lead, -0.05)
        direction = np.array([0.0, np.cos(phi), np.sin(phi)])
        normal = np.array([0.0, -np.sin(phi), np.cos(phi)])  # the lid's top face
        return hinge + rot @ (along * length * direction + off * normal)

    return [
        Phase("lid_behind", lambda s: lid_point(s, 0.0, 0.9, 0.05) + [0, 0, 0.03], CLOSE, tol=0.015, max_steps=80),
        Phase("lid_touch", lambda s: lid_point(s, 0.0, 0.85, 0.018), CLOSE, tol=0.01, max_steps=50, speed=0.3),
        Phase("lid_push", lambda s: lid_point(s, 0.35, 0.8, 0.012), CLOSE, tol=0.004, max_steps=120, speed=0.3,
              verify=lambda s: env.lid_angle < 0.08, retry_from=first_index, done_when=lambda s: env.lid_angle < 0.03),
        Phase(retreat, None, CLOSE, offset=(0.0, 0.0, 0.06), tol=0.02, max_steps=30),
    ]  # fmt: skip


@lru_cache(maxsize=None)
def coffee_class() -> type:
    """Coffee: put the pod into the machine's holder and close the lid (our own primitive-built machine)."""
    import_robosuite()
    from robosuite.models.objects import CylinderObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.placement_samplers import SequentialCompositeSampler

    class Coffee(table_top_class()):
        def _load_model(self) -> None:
            arena = robot_on_table(self)
            self.machine = coffee_machine_object()
            r, hh = COFFEE["pod"]
            self.pod = CylinderObject(name="pod", size=[r, hh], rgba=[0.55, 0.35, 0.15, 1], density=300.0, friction=[1.5, 0.005, 0.0001])
            if self.placement_initializer is None:
                s = SequentialCompositeSampler(name="ObjectSampler")
                s.append_sampler(uniform_sampler("MachineSampler", [self.machine], [0.02, 0.10], [-0.12, 0.12], self.table_offset, rotation=0.0))
                s.append_sampler(uniform_sampler("PodSampler", [self.pod], [-0.16, -0.02], [-0.16, 0.16], self.table_offset))
                self.placement_initializer = s
            else:
                self.placement_initializer.reset()
                self.placement_initializer.add_objects_to_sampler("MachineSampler", self.machine)
                self.placement_initializer.add_objects_to_sampler("PodSampler", self.pod)
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r_.robot_model for r_ in self.robots], mujoco_objects=[self.machine, self.pod])

        def _setup_references(self) -> None:
            super()._setup_references()
            self.machine_body_id = self.sim.model.body_name2id(self.machine.root_body)
            self.pod_body_id = self.sim.model.body_name2id(self.pod.root_body)
            self.lid_joint = [j for j in self.sim.model.joint_names if j and j.endswith("lid_hinge")][0]

        def _reset_internal(self) -> None:
            super()._reset_internal()
            self.sim.data.set_joint_qpos(self.lid_joint, COFFEE["lid_open"])
            self.sim.forward()

        @property
        def lid_angle(self) -> float:
            return float(self.sim.data.get_joint_qpos(self.lid_joint))

        def _check_success(self) -> bool:
            holder = self.sim.data.body_xpos[self.machine_body_id]
            pod = self.sim.data.body_xpos[self.pod_body_id]
            inside = np.linalg.norm(pod[:2] - holder[:2]) < 0.012 and pod[2] < holder[2] + 0.01
            gripper = self.robots[0].gripper["right"]
            return bool(inside and self.lid_angle < 0.08 and not self._check_grasp(gripper=gripper, object_geoms=self.pod))

    return Coffee

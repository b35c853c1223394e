"""The task registry: what each benchmark task is, what is relevant in it, and how the expert solves it.

A :class:`TaskSpec` is plain data plus three factories (environment, expert, success), so listing tasks
(``afp sim tasks``) never imports robosuite. The D1-style initial-state distributions follow MimicGen's
idea (wider object placement than the robosuite defaults, free yaw); their exact ranges are ours and are
stated per task below.
"""

from __future__ import annotations

import json
from importlib import resources

import numpy as np

from afp.errors import UserError
from afp.sim.taskspec import CONTROL_FREQ, DEFAULT_CAMERAS, PANDA_START_YAW, TaskSpec, base_kwargs  # noqa: F401 (re-exported)

# -- environments --------------------------------------------------------------------------------------


def _lift_env():
    from robosuite.environments.manipulation.lift import Lift

    from afp.sim.envs import uniform_sampler

    kw = base_kwargs()
    kw["placement_initializer"] = uniform_sampler("ObjectSampler", None, [-0.10, 0.10], [-0.10, 0.10], (0, 0, 0.8))
    return Lift, kw


def _stack_env():
    from robosuite.environments.manipulation.stack import Stack

    return Stack, base_kwargs()


def _stack_three_env():
    from afp.sim.envs import stack_three_class

    return stack_three_class(), base_kwargs()


def _three_piece_env():
    from afp.sim.envs import three_piece_assembly_class

    return three_piece_assembly_class(), base_kwargs()


def _coffee_env():
    from afp.sim.envs import coffee_class

    return coffee_class(), base_kwargs()


def _square_env():
    from robosuite.environments.manipulation.nut_assembly import NutAssemblySquare
    from robosuite.utils.placement_samplers import SequentialCompositeSampler

    from afp.sim.envs import uniform_sampler

    table = (0, 0, 0.82)
    sampler = SequentialCompositeSampler(name="ObjectSampler")
    sampler.append_sampler(uniform_sampler("SquareNutSampler", None, [-0.20, -0.06], [0.05, 0.25], table, z_offset=0.02))
    sampler.append_sampler(uniform_sampler("RoundNutSampler", None, [-0.115, -0.11], [-0.225, -0.11], table, z_offset=0.02))
    kw = base_kwargs()
    kw["placement_initializer"] = sampler
    return NutAssemblySquare, kw


# -- experts -------------------------------------------------------------------------------------------
def _cube_yaw(body: str):
    from afp.sim.experts import nearest_symmetric_yaw

    return lambda s: nearest_symmetric_yaw(s.body_yaw(body), s.eef_yaw, np.pi / 2)


def _lift_expert(sim):
    from afp.sim.experts import CLOSE, OPEN, Phase, PhaseMachine, above

    cube = lambda s: s.body_pos("cube_main")  # noqa: E731
    return PhaseMachine(
        [
            Phase("approach", above(cube, 0.10), OPEN, yaw=_cube_yaw("cube_main"), tol=0.015),
            Phase("descend", cube, OPEN, tol=0.01, max_steps=40, speed=0.3),
            Phase("grasp", None, CLOSE, hold=10, tol=0.03, max_steps=15),
            Phase("lift", None, CLOSE, offset=(0, 0, 0.15), tol=0.02, hold=10),
        ]
    )


def _place_on(top: str, bottom: str, half_top: float, half_bottom: float, others: tuple[str, ...] = (), first_index: int = 0):
    from afp.sim.experts import box_grasp_yaw, pick_and_place

    held = lambda s: s.body_pos(top)  # noqa: E731
    goal = lambda s: s.body_pos(bottom) + np.array([0.0, 0.0, half_top + half_bottom + 0.004])  # noqa: E731
    yaw = box_grasp_yaw(top, others + (bottom,))
    return pick_and_place(held, held, goal, grasp_yaw=yaw, release_above=0.006, first_index=first_index)


def _stack_expert(sim):
    from afp.sim.experts import PhaseMachine

    return PhaseMachine(_place_on("cubeA_main", "cubeB_main", 0.02, 0.025))


def _stack_three_expert(sim):
    from afp.sim.experts import PhaseMachine

    first = _place_on("cubeA_main", "cubeB_main", 0.02, 0.025, others=("cubeC_main",))
    second = _place_on("cubeC_main", "cubeA_main", 0.02, 0.02, others=("cubeB_main",), first_index=len(first))
    return PhaseMachine(first + second)


SQUARE_GRASP_YAW_OFFSET = np.pi / 2  # the Panda's fingers close across the nut's handle bar at this yaw


def _square_expert(sim):
    from afp.sim.experts import PhaseMachine, nearest_symmetric_yaw, pick_and_place, wrap

    handle = lambda s: s.site_pos("SquareNut_handle_site")  # noqa: E731
    centre = lambda s: s.body_pos("SquareNut_main")  # noqa: E731
    peg_top = lambda s: s.body_pos("peg1") + np.array([0.0, 0.0, 0.1 + 0.03])  # noqa: E731
    grasp_yaw = lambda s: nearest_symmetric_yaw(s.body_yaw("SquareNut_main") + SQUARE_GRASP_YAW_OFFSET, s.eef_yaw, np.pi)  # noqa: E731

    def place_yaw(s):
        # Turn the held nut so its square hole lines up with the axis-aligned peg. The square is symmetric
        # under quarter turns; of those, skip the one that points the handle (and so the gripper) away
        # from the robot: with the eef 5 cm beyond the peg the Panda is at the edge of its reach.
        # Of the other three, take the one that leaves the wrist closest to its start yaw (joint limits).
        nut = s.body_yaw("SquareNut_main")
        turns = [wrap(o - nut) for o in (np.pi / 2, np.pi, -np.pi / 2)]
        best = min(turns, key=lambda d: abs(wrap(s.eef_yaw + d - PANDA_START_YAW)))
        return s.eef_yaw + best

    return PhaseMachine(pick_and_place(handle, centre, peg_top, grasp_yaw=grasp_yaw, place_yaw=place_yaw, lift=0.08, release_above=0.0))


def _insert_into(piece: str, holder: str, drop_z: float, others: tuple[str, ...], first_index: int = 0):
    """Pick ``piece`` and release it, turned to the holder's yaw, ``drop_z`` above the holder's centre."""
    from afp.sim.experts import box_grasp_yaw, pick_and_place, wrap

    held = lambda s: s.body_pos(piece)  # noqa: E731
    goal = lambda s: s.body_pos(holder) + np.array([0.0, 0.0, drop_z])  # noqa: E731

    def place_yaw(s):
        # of the four quarter turns that line the piece up with the holder, the one nearest the wrist's home
        p = s.body_yaw(piece)
        turns = [wrap(s.body_yaw(holder) + k * np.pi / 2 - p) for k in range(4)]
        return s.eef_yaw + min(turns, key=lambda d: abs(wrap(s.eef_yaw + d - PANDA_START_YAW)))

    grasp_yaw = box_grasp_yaw(piece, others + (holder,), home_yaw=PANDA_START_YAW)
    return pick_and_place(held, held, goal, grasp_yaw=grasp_yaw, place_yaw=place_yaw, lift=0.10, first_index=first_index)


def _three_piece_expert(sim):
    from afp.sim.experts import PhaseMachine

    # piece1 (half height 0.02) leaves the fingers when its bottom clears the base's walls (top at +0.02)
    first = _insert_into("piece1_root", "assembly_base_root", 0.02 + 0.02 + 0.006, ("piece2_main",))
    # piece2 (half height 0.015) over piece1's walls (top at +0.02 from piece1's centre)
    second = _insert_into("piece2_main", "piece1_root", 0.02 + 0.015 + 0.006, ("assembly_base_root",), first_index=len(first))
    return PhaseMachine(first + second)


def _coffee_expert(sim):
    """Pod into the holder (fingers along x, away from the lid), then push the lid shut along its arc."""
    from afp.sim.envs import COFFEE, close_coffee_lid_phases
    from afp.sim.experts import PhaseMachine, nearest_symmetric_yaw, pick_and_place

    h = COFFEE["holder"]
    holder_top = h["floor_half_height"] + h["wall_half_height"]
    pod = lambda s: s.body_pos("pod_main")  # noqa: E731
    holder = lambda s: s.body_pos("coffee_machine_root")  # noqa: E731
    drop = lambda s: holder(s) + np.array([0.0, 0.0, holder_top + COFFEE["pod"][1] + 0.012])  # noqa: E731
    fingers_along_x = lambda s: nearest_symmetric_yaw(0.0 - (s.finger_axis_yaw - s.eef_yaw), s.eef_yaw, np.pi)  # noqa: E731
    phases = pick_and_place(pod, pod, drop, grasp_yaw=fingers_along_x, place_yaw=fingers_along_x, lift=0.10)
    phases += close_coffee_lid_phases(sim.env, len(phases), retreat="retreat")
    return PhaseMachine(phases)


# -- registry ------------------------------------------------------------------------------------------
TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        TaskSpec(
            name="lift",
            title="Lift",
            instruction="lift the red cube",
            horizon=120,
            relevant_prefixes=("cube_",),
            keepout_bodies=("cube_main",),
            env_factory=_lift_env,
            expert_factory=_lift_expert,
            init_distribution="cube xy uniform in +-0.10 m around the table centre, yaw uniform",
        ),
        TaskSpec(
            name="stack",
            title="Stack",
            instruction="stack the red cube on the green cube",
            horizon=250,
            relevant_prefixes=("cubeA_", "cubeB_"),
            keepout_bodies=("cubeA_main", "cubeB_main"),
            env_factory=_stack_env,
            expert_factory=_stack_expert,
            init_distribution="robosuite Stack: both cubes xy uniform in +-0.08 m, yaw uniform",
        ),
        TaskSpec(
            name="stack_three_d1",
            title="Stack Three D1",
            instruction="stack the red cube on the green cube, then the blue cube on the red cube",
            horizon=500,
            relevant_prefixes=("cubeA_", "cubeB_", "cubeC_"),
            keepout_bodies=("cubeA_main", "cubeB_main", "cubeC_main"),
            env_factory=_stack_three_env,
            expert_factory=_stack_three_expert,
            init_distribution="three cubes xy uniform in +-0.10 m (non-overlapping), yaw uniform",
        ),
        TaskSpec(
            name="three_piece_assembly_d1",
            title="Three Piece Assembly D1",
            instruction="put the orange piece into the grey base, then the blue piece into the orange piece",
            horizon=500,
            relevant_prefixes=("assembly_base_", "piece1_", "piece2_"),
            keepout_bodies=("assembly_base_root", "piece1_root", "piece2_main"),
            env_factory=_three_piece_env,
            expert_factory=_three_piece_expert,
            init_distribution="base, piece 1 and piece 2 each xy uniform in x +-0.12, y +-0.14 m (non-overlapping), yaw uniform",
        ),
        TaskSpec(
            name="coffee_d1",
            title="Coffee D1",
            instruction="put the pod into the coffee machine and close the lid",
            horizon=500,
            relevant_prefixes=("coffee_machine_", "pod_"),
            keepout_bodies=("coffee_machine_root", "coffee_machine_column_main", "pod_main"),
            env_factory=_coffee_env,
            expert_factory=_coffee_expert,
            init_distribution="machine x in [0.02, 0.10], y in +-0.12 m (fixed yaw); pod x in [-0.16, -0.02], y +-0.16 m; lid open 1.5 rad",
        ),
        TaskSpec(
            name="square_d1",
            title="Square D1",
            instruction="put the square nut onto the square peg",
            horizon=400,
            relevant_prefixes=("SquareNut_", "peg1"),
            keepout_bodies=("SquareNut_main", "peg1"),
            env_factory=_square_env,
            expert_factory=_square_expert,
            exclude_distractors=("SquareNutObject", "RoundNutObject"),
            init_distribution="square nut x in [-0.20, -0.06], y in [0.05, 0.25] m from the table centre, yaw uniform; peg fixed",
        ),
    )
}


# Tasks that live in their own modules (one module per scene family): each exports ``TASK`` (a TaskSpec)
# or ``TASKS_DEFINED`` (a tuple of them). Importing them must not import robosuite. Every module listed
# must import: a missing or broken one is an error at import time, never a task silently left out.
TASK_MODULES: tuple[str, ...] = (
    "afp.sim.task_lift_cue",
    "afp.sim.task_threading",
    "afp.sim.task_mug_cleanup",
    "afp.sim.task_coffee_preparation",
    "afp.sim.task_kitchen",
)


def _register_task_modules() -> None:
    from importlib import import_module

    for module_name in TASK_MODULES:
        module = import_module(module_name)
        specs = getattr(module, "TASKS_DEFINED", None) or (module.TASK,)
        for spec in specs:
            if spec.name in TASKS:
                raise ValueError(f"task {spec.name!r} from {module_name} is already registered")
            TASKS[spec.name] = spec


_register_task_modules()


# -- mask parts: what the behavioural measures score attention on ---------------------------------
PARTS_DIRNAME = "afp_mask_parts"
"""Folder inside a collected dataset with one mask store per part (``<dataset>/afp_mask_parts/<part>``)."""

SHORTCUT_CUES: dict[str, tuple[str, ...]] = {"lift_cue": ("cue_",), "reach_cue": ("cue_",)}
"""Body-name prefixes of each task's designed shortcut cue (not relevant; the mask leaves it out). Every task
built on the lift_cue scenes has the cue: without an entry here its cue share and its ood_cue /
ood_distractors splits were not measured (reach_cue until 2026-12-24)."""


def part_prefixes(task: TaskSpec) -> dict[str, tuple[str, ...]]:
    """Body-name prefixes of each mask part of ``task``: its objects (no robot), the robot, its shortcut
    cue (when it has one) and the OOD distractors. A part with no prefixes is left out."""
    from afp.sim.masks import ROBOT_PREFIXES
    from afp.sim.scene import DISTRACTOR_PREFIX

    parts = {"objects": task.relevant_prefixes, "robot": ROBOT_PREFIXES, "cue": SHORTCUT_CUES.get(task.name, ()),
             "distractors": (DISTRACTOR_PREFIX,)}
    return {k: tuple(v) for k, v in parts.items() if v}


def ood_splits(task: TaskSpec) -> tuple[str, ...]:
    """The OOD settings that differ for this task: ``ood`` always; ``ood_cue`` and ``ood_distractors``
    only where the task has a shortcut cue (elsewhere ``ood_cue`` would be ID and ``ood_distractors`` OOD)."""
    return ("ood", "ood_cue", "ood_distractors") if task.name in SHORTCUT_CUES else ("ood",)


class UnknownTaskError(UserError, KeyError):
    """No task of that name; the message lists the known ones."""

    def __str__(self) -> str:
        return str(self.args[0])


def get_task(name: str) -> TaskSpec:
    key = name.strip().lower().replace("-", "_").replace(" ", "_")
    if key not in TASKS:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS[key]


def measured_expert_success() -> dict[str, dict]:
    """The scripted experts' success rates measured by ``afp sim tasks --measure`` (shipped with afp)."""
    path = resources.files("afp") / "assets" / "sim_expert_success.json"
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, OSError, json.JSONDecodeError):
        return {}

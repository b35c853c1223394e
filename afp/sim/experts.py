"""Scripted experts: phase machines on top of robosuite's default Panda OSC controller.

The controller takes ``[dx dy dz dax day daz grip]`` in [-1, 1] (+-0.05 m and +-0.5 rad per 20 Hz step;
grip -1 opens, +1 closes). Every expert here is a list of phases; a phase names a target for the end
effector (a function of the live simulator state, so targets follow objects that move), a gripper
command and when it is done. Transport phases aim the *held object* at its goal
(``eef + goal - object``), which absorbs whatever offset the grasp left.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

OPEN, CLOSE = -1.0, 1.0
POS_SCALE, ROT_SCALE = 0.05, 0.5  # metres / radians per unit action (default_panda.json)


def yaw_of(xmat: np.ndarray) -> float:
    m = np.asarray(xmat).reshape(3, 3)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def nearest_symmetric_yaw(target: float, current: float, period: float) -> float:
    """The angle ``target + k * period`` closest to ``current`` (objects with rotational symmetry)."""
    k = np.round((current - target) / period)
    return float(target + k * period)


class Sim:
    """Read-only views of the live simulator that experts need (positions, yaws, eef)."""

    def __init__(self, env) -> None:
        self.env = env
        self.model = env.sim.model._model
        self.data = env.sim.data._data
        self.eef_site = env.robots[0].eef_site_id["right"]

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self.model.body(name).id].copy()

    def body_yaw(self, name: str) -> float:
        return yaw_of(self.data.xmat[self.model.body(name).id])

    def site_pos(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.model.site(name).id].copy()

    @property
    def eef_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.eef_site].copy()

    @property
    def eef_yaw(self) -> float:
        return yaw_of(self.data.site_xmat[self.eef_site])

    @property
    def finger_axis_yaw(self) -> float:
        """Yaw of the line the two fingers close along (the Panda's is not the eef site's x axis)."""
        d = self.body_pos("gripper0_right_leftfinger") - self.body_pos("gripper0_right_rightfinger")
        return float(np.arctan2(d[1], d[0]))

    @property
    def eef_rot(self) -> np.ndarray:
        return self.data.site_xmat[self.eef_site].reshape(3, 3).copy()


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_error(desired: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle vector (world frame) that rotates ``current`` onto ``desired``."""
    r = desired @ current.T
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


Target = Callable[[Sim], np.ndarray]
Yaw = Callable[[Sim], float | None]


@dataclass
class Phase:
    """Drive the eef to ``target`` (and ``yaw`` if given) with gripper ``grip``.

    Done after ``hold`` steps once within ``tol`` metres (and 0.05 rad), or after ``max_steps``.
    ``target=None`` means "where the eef was when the phase began, plus ``offset``": a pure gripper
    phase (offset zero) stays put for ``hold`` steps, a lift rises straight up.
    """

    name: str
    target: Target | None
    grip: float
    yaw: Yaw | None = None
    tol: float = 0.01
    hold: int = 0
    max_steps: int = 80
    speed: float = 0.5  # max fraction of the controller's step size
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    verify: Callable[[Sim], bool] | None = None  # checked when the phase ends; False -> go back
    retry_from: int = 0  # phase index to go back to (counted within this machine)
    done_when: Callable[[Sim], bool] | None = None  # ends the phase early (e.g. "the lid is shut")


class PhaseMachine:
    """Runs phases in order; :meth:`act` returns the next action, :attr:`done` when the last ends."""

    def __init__(self, phases: list[Phase], gain: float = 8.0, rot_gain: float = 2.0, max_retries: int = 2) -> None:
        if not phases:
            raise ValueError("a phase machine needs at least one phase")
        self.phases = phases
        self.gain, self.rot_gain = gain, rot_gain
        self.index = 0
        self.retries = 0
        self.max_retries = max_retries
        self._steps = 0
        self._held = 0
        self._anchor: np.ndarray | None = None
        self._yaw_goal: float | None = None
        self._rot0: np.ndarray | None = None  # the start orientation (gripper down); only its yaw changes

    @property
    def done(self) -> bool:
        return self.index >= len(self.phases)

    @property
    def phase(self) -> str:
        return "done" if self.done else self.phases[self.index].name

    def act(self, sim: Sim) -> np.ndarray:
        action = np.zeros(7)
        if self.done:
            action[6] = self.phases[-1].grip
            return action
        p = self.phases[self.index]
        if self._rot0 is None:
            self._rot0, self._yaw0 = sim.eef_rot, sim.eef_yaw
            self._yaw_goal = self._yaw0
        if self._steps == 0:
            self._anchor = sim.eef_pos
            if p.yaw is not None:
                self._yaw_goal = p.yaw(sim)
        target = p.target(sim) if p.target is not None else self._anchor + np.asarray(p.offset)
        err = target - sim.eef_pos
        action[:3] = np.clip(err * self.gain, -p.speed, p.speed)
        # Hold the gripper pointing down at the goal yaw (delta OSC would let a knock tilt it for good).
        desired = rot_z(self._yaw_goal - self._yaw0) @ self._rot0
        rot_err = rotation_error(desired, sim.eef_rot)
        action[3:6] = np.clip(rot_err * self.rot_gain, -0.6, 0.6)
        yaw_err = wrap(self._yaw_goal - sim.eef_yaw)  # done-test on yaw only: a held load may tilt it a little
        action[6] = p.grip
        self._steps += 1
        reached = bool(np.linalg.norm(err) < p.tol and abs(yaw_err) < 0.05)
        if reached:
            self._held += 1
        finished = p.done_when is not None and p.done_when(sim)
        if finished or (reached and self._held > p.hold) or self._steps >= p.max_steps:
            self._steps = self._held = 0
            if p.verify is not None and not p.verify(sim) and self.retries < self.max_retries:
                self.retries += 1
                self.index = p.retry_from
            else:
                self.index += 1
        return action


def above(get: Target, dz: float) -> Target:
    return lambda s: get(s) + np.array([0.0, 0.0, dz])


def carry(held: Target, goal: Target) -> Target:
    """Eef target that brings the held point ``held`` onto ``goal``."""
    return lambda s: s.eef_pos + goal(s) - held(s)


def pick_and_place(
    grasp_point: Target,
    held_point: Target,
    goal: Target,
    *,
    grasp_yaw: Yaw | None = None,
    place_yaw: Yaw | None = None,
    approach: float = 0.10,
    lift: float = 0.12,
    release_above: float = 0.0,
    close_steps: int = 10,
    first_index: int = 0,
) -> list[Phase]:
    """Phases for one pick-and-place: above, descend, close, lift, move over goal, lower, open, retreat.

    ``first_index`` is where these phases start in the machine: a lift that did not bring the object up
    (a missed grasp) goes back to this pick's approach instead of carrying thin air.
    """
    start: dict[str, float] = {}

    def remember(s: Sim) -> np.ndarray:
        start["z"] = float(held_point(s)[2])
        return grasp_point(s)

    def lifted(s: Sim) -> bool:
        return float(held_point(s)[2]) > start.get("z", -np.inf) + 0.5 * lift

    return [
        Phase("approach", above(grasp_point, approach), OPEN, yaw=grasp_yaw, tol=0.015, max_steps=80),
        Phase("descend", remember, OPEN, tol=0.01, max_steps=40, speed=0.3),
        Phase("grasp", None, CLOSE, hold=close_steps, tol=0.03, max_steps=close_steps + 5),
        Phase("lift", None, CLOSE, offset=(0.0, 0.0, lift), tol=0.02, max_steps=60, verify=lifted, retry_from=first_index),
        Phase("transport", carry(held_point, above(goal, lift)), CLOSE, yaw=place_yaw, tol=0.01, max_steps=120),
        Phase("lower", carry(held_point, above(goal, release_above)), CLOSE, tol=0.006, max_steps=80, speed=0.25),
        Phase("release", None, OPEN, hold=8, tol=0.03, max_steps=15),
        Phase("retreat", None, OPEN, offset=(0.0, 0.0, 0.08), tol=0.02, max_steps=30),
    ]


def box_grasp_yaw(box: str, neighbours: tuple[str, ...] = (), clearance: float = 0.15, home_yaw: float | None = None) -> Yaw:
    """Eef yaw that puts the fingers across a box's faces, on the side away from nearby objects.

    A box allows two finger axes (its face normals); if another object stands close along one of them
    an open finger would land on it, so take the axis most perpendicular to the nearest neighbours.
    Ties go to the yaw nearest the current one, or nearest ``home_yaw`` when given (tasks that turn
    the wrist a lot would otherwise walk it into its joint limit).
    """

    def choose(s: Sim) -> float:
        offset = s.finger_axis_yaw - s.eef_yaw
        ref = s.eef_yaw if home_yaw is None else home_yaw
        centre = s.body_pos(box)
        near = [s.body_pos(n) - centre for n in neighbours]
        near = [d for d in near if np.linalg.norm(d[:2]) < clearance]
        best, best_key = None, None
        for k in (0, 1):
            finger = s.body_yaw(box) + k * np.pi / 2
            eef = nearest_symmetric_yaw(finger - offset, ref, np.pi)
            blocked = max((abs(np.cos(finger - np.arctan2(d[1], d[0]))) for d in near), default=0.0)
            key = (round(blocked, 1), abs(wrap(eef - ref)))
            if best_key is None or key < best_key:
                best, best_key = eef, key
        return float(best)

    return choose

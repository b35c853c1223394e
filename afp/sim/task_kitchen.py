"""Kitchen D1: switch the stove on, put the pot on it, put the bread in the pot, serve the pot, switch off.

Our own long-horizon scene in the spirit of MimicGen's Kitchen, built from MuJoCo primitives on robosuite:

* a heavy **stove**: a flat dark plate with a red burner disc and, on its front edge (the robot's side),
  a yellow **switch knob** on a slide joint along the stove's y axis. The knob's joint position is the
  stove's state: off at the -y end, on once pushed towards +y. Joint friction holds it where it is left;
* a **pot**: an open square box (floor + four walls) with a handle bar sticking out of one side;
* a piece of **bread**: a small tan box;
* a **serving plate**: a flat green square on the table.

The env tracks what the end state alone cannot show: whether the stove was on while the pot stood on the
burner ("cooked"). Success is the end state of the whole sequence: cooked, stove off again, bread inside
the pot, pot resting on the serving plate, gripper released.

The expert is one phase machine: a push along the switch's track (closed fingers against the knob's
side), a pick-and-place of the pot by its handle onto the burner, a pick-and-place of the bread dropped
into the pot, the pot carried by its handle onto the plate, and a push of the knob back.

robosuite is imported inside functions only (``afp sim tasks`` lists tasks without it).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from afp.sim.taskspec import PANDA_START_YAW, TaskSpec, base_kwargs

# Geometry (metres; half sizes unless named otherwise), in each object's own frame.
KITCHEN = {
    "stove_half": (0.09, 0.09, 0.01),  # the plate
    "stove_base_half_height": 0.012,  # plate + burner: the base's bounding half height
    "burner": dict(xy=(0.025, 0.0), radius=0.05, half_height=0.002),
    "knob_half": (0.012, 0.012, 0.015),
    "knob_x": -0.065,  # the knob's track runs along y at this x (the stove's front, facing the robot)
    "knob_y_off": -0.03,  # knob centre at joint position 0
    "knob_travel": 0.05,  # joint range [0, travel]
    "on_above": 0.035,  # joint position above which the stove is on
    "off_below": 0.015,  # ... and below which it is off
    "pot": dict(outer_half=0.045, floor_half_height=0.004, wall_half=0.005, wall_half_height=0.02),
    "handle_half": (0.03, 0.01, 0.008),  # along the pot's +x, centred this far out:
    "handle_x": 0.045 + 0.03,
    "bread_half": (0.022, 0.016, 0.014),
    "plate_half": (0.065, 0.065, 0.003),
}
POT_HALF_HEIGHT = KITCHEN["pot"]["floor_half_height"] + KITCHEN["pot"]["wall_half_height"]
HANDLE_Z = POT_HALF_HEIGHT - KITCHEN["handle_half"][2] - 0.006  # handle centre height in the pot frame
BURNER_TOP = KITCHEN["stove_base_half_height"]  # burner's top above the stove's root (its base centre)

COLOURS = {
    "stove": (0.12, 0.12, 0.13, 1),
    "burner": (0.85, 0.25, 0.08, 1),
    "track": (0.45, 0.45, 0.47, 1),
    "knob": (0.95, 0.85, 0.1, 1),
    "pot": (0.25, 0.45, 0.8, 1),
    "bread": (0.8, 0.58, 0.3, 1),
    "plate": (0.2, 0.7, 0.3, 1),
}


def stove_object(name: str = "stove"):
    """Stove plate with a burner disc and a switch knob on a slide joint (the stove's on/off state)."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.objects import BoxObject, CompositeBodyObject, CompositeObject

    sx, sy, sz = KITCHEN["stove_half"]
    hh = KITCHEN["stove_base_half_height"]
    b = KITCHEN["burner"]
    plate_z = -hh + sz
    track_y = KITCHEN["knob_y_off"] + KITCHEN["knob_travel"] / 2
    track_half_y = KITCHEN["knob_travel"] / 2 + KITCHEN["knob_half"][1] + 0.005
    base = CompositeObject(
        name="base",
        total_size=[sx, sy, hh],
        geom_types=["box", "cylinder", "box"],
        geom_sizes=[[sx, sy, sz], [b["radius"], b["half_height"]], [0.018, track_half_y, 0.001]],
        geom_locations=[[0.0, 0.0, plate_z], [b["xy"][0], b["xy"][1], plate_z + sz + b["half_height"]], [KITCHEN["knob_x"], track_y, plate_z + sz + 0.001]],
        geom_rgbas=[COLOURS["stove"], COLOURS["burner"], COLOURS["track"]],
        locations_relative_to_center=True,
        obj_types="all",
        rgba=list(COLOURS["stove"]),
        density=8000.0,
        geom_frictions=[(1.0, 0.005, 0.0001)] * 3,
    )
    kx, ky, kz = KITCHEN["knob_half"]
    knob = BoxObject(name="knob", size=[kx, ky, kz], rgba=list(COLOURS["knob"]), density=500.0)
    slide = {
        "name": "knob_slide", "type": "slide", "axis": "0 1 0", "pos": "0 0 0", "limited": "true",
        "range": f"0 {KITCHEN['knob_travel']}", "frictionloss": "1.0", "damping": "2.0",
    }  # fmt: skip
    # the knob floats 1 mm above the plate (its joint carries it), so it slides without rubbing the plate
    knob_z = plate_z + sz + 0.002 + 0.001 + kz
    return CompositeBodyObject(
        name=name,
        objects=[base, knob],
        object_locations=[np.zeros(3), np.array([KITCHEN["knob_x"], KITCHEN["knob_y_off"], knob_z])],
        object_quats=[None, None],
        object_parents=[None, None],
        body_joints={knob.root_body: [slide]},
    )


def pot_object(name: str = "pot"):
    """An open square pot (floor + four walls) with a handle bar along its +x, from MuJoCo boxes."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.objects import CompositeObject

    p = KITCHEN["pot"]
    o, fh, w, wh = p["outer_half"], p["floor_half_height"], p["wall_half"], p["wall_half_height"]
    total_h = fh + wh
    floor_z, wall_z = -total_h + fh, -total_h + 2 * fh + wh
    c = o - w
    sizes = [[o, o, fh], [w, o, wh], [w, o, wh], [o - 2 * w, w, wh], [o - 2 * w, w, wh], list(KITCHEN["handle_half"])]
    locs = [[0, 0, floor_z], [c, 0, wall_z], [-c, 0, wall_z], [0, c, wall_z], [0, -c, wall_z], [KITCHEN["handle_x"], 0, HANDLE_Z]]
    # the bounding box's radius covers the handle's tip (placement keeps other objects clear of it)
    reach = (KITCHEN["handle_x"] + KITCHEN["handle_half"][0]) / np.sqrt(2)
    return CompositeObject(
        name=name, total_size=[reach, reach, total_h], geom_types=["box"] * 6, geom_sizes=sizes,
        geom_locations=locs, locations_relative_to_center=True, obj_types="all", rgba=list(COLOURS["pot"]),
        density=500.0, geom_frictions=[(1.2, 0.005, 0.0001)] * 6,
    )  # fmt: skip


@lru_cache(maxsize=None)
def kitchen_class() -> type:
    """Kitchen: stove on, pot on the burner, bread into the pot, pot onto the serving plate, stove off."""
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.errors import RandomizationError
    from robosuite.utils.placement_samplers import SequentialCompositeSampler

    from afp.sim.envs import robot_on_table, table_top_class, uniform_sampler

    class Kitchen(table_top_class()):
        def _load_model(self) -> None:
            arena = robot_on_table(self)
            self.stove = stove_object()
            self.pot = pot_object()
            bh, ph = KITCHEN["bread_half"], KITCHEN["plate_half"]
            self.bread = BoxObject(name="bread", size=list(bh), rgba=list(COLOURS["bread"]), density=300.0, friction=[1.5, 0.005, 0.0001])
            self.plate = BoxObject(name="serving", size=list(ph), rgba=list(COLOURS["plate"]), density=6000.0)
            objects = [self.stove, self.plate, self.pot, self.bread]
            if self.placement_initializer is None:
                s = SequentialCompositeSampler(name="ObjectSampler")
                t = self.table_offset
                s.append_sampler(uniform_sampler("StoveSampler", [self.stove], *STOVE_RANGE, t, rotation=0.0, z_offset=0.002))
                for name, obj in (("PlateSampler", self.plate), ("PotSampler", self.pot), ("BreadSampler", self.bread)):
                    s.append_sampler(uniform_sampler(name, [obj], *ITEM_RANGE, t, z_offset=0.002))
                self.placement_initializer = s
            else:
                self.placement_initializer.reset()
                for name, obj in (("StoveSampler", self.stove), ("PlateSampler", self.plate), ("PotSampler", self.pot), ("BreadSampler", self.bread)):
                    self.placement_initializer.add_objects_to_sampler(name, obj)
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=objects)

        def _setup_references(self) -> None:
            super()._setup_references()
            ids = self.sim.model.body_name2id
            self.stove_body_id = ids(self.stove.root_body)
            self.pot_body_id = ids(self.pot.root_body)
            self.bread_body_id = ids(self.bread.root_body)
            self.plate_body_id = ids(self.plate.root_body)
            self.knob_joint = [j for j in self.sim.model.joint_names if j and j.endswith("knob_slide")][0]

        def _reset_internal(self) -> None:
            # Four objects on a crowded table: a sequential draw can leave no room for the last one.
            # Draw again (the rng runs on, so the layout stays a function of the episode seed).
            for attempt in range(PLACEMENT_ATTEMPTS):
                try:
                    super()._reset_internal()
                    break
                except RandomizationError:
                    if attempt == PLACEMENT_ATTEMPTS - 1:
                        raise
            self.sim.data.set_joint_qpos(self.knob_joint, 0.0)
            self.sim.forward()
            self.was_on = False
            self.cooked = False  # the stove was on while the pot stood on the burner

        def _post_action(self, action):
            # Sub-goal memory, updated every control step: the end state cannot show that cooking happened.
            if self.stove_on:
                self.was_on = True
                if self.pot_on_burner():
                    self.cooked = True
            return super()._post_action(action)

        # -- state ------------------------------------------------------------------------------------
        @property
        def knob_position(self) -> float:
            return float(self.sim.data.get_joint_qpos(self.knob_joint))

        @property
        def stove_on(self) -> bool:
            return self.knob_position > KITCHEN["on_above"]

        @property
        def stove_off(self) -> bool:
            return self.knob_position < KITCHEN["off_below"]

        def _frame(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
            d = self.sim.data
            return np.array(d.body_xpos[body_id]), np.array(d.body_xmat[body_id]).reshape(3, 3)

        def burner_top(self) -> np.ndarray:
            pos, rot = self._frame(self.stove_body_id)
            bx, by = KITCHEN["burner"]["xy"]
            return pos + rot @ np.array([bx, by, BURNER_TOP])

        def pot_on_burner(self) -> bool:
            """The pot stands upright on the burner disc (centre over it, bottom on its top)."""
            pot, rot = self._frame(self.pot_body_id)
            top = self.burner_top()
            centred = np.linalg.norm(pot[:2] - top[:2]) < KITCHEN["burner"]["radius"] - 0.015
            resting = abs(pot[2] - POT_HALF_HEIGHT - top[2]) < 0.006
            return bool(centred and resting and rot[2, 2] > 0.97)

        def bread_in_pot(self) -> bool:
            """The bread's centre lies inside the pot's walls, below the rim, above the floor."""
            pot, rot = self._frame(self.pot_body_id)
            bread = np.array(self.sim.data.body_xpos[self.bread_body_id])
            local = rot.T @ (bread - pot)
            p = KITCHEN["pot"]
            inner = p["outer_half"] - 2 * p["wall_half"]
            floor_top = -POT_HALF_HEIGHT + 2 * p["floor_half_height"]
            return bool(np.all(np.abs(local[:2]) < inner) and floor_top < local[2] < POT_HALF_HEIGHT)

        def pot_on_plate(self) -> bool:
            """The pot stands upright on the serving plate, its centre well inside the plate."""
            pot, rot = self._frame(self.pot_body_id)
            plate, prot = self._frame(self.plate_body_id)
            local = prot.T @ (pot - plate)
            ph = KITCHEN["plate_half"]
            inside = np.all(np.abs(local[:2]) < np.array(ph[:2]) - 0.025)
            resting = abs(local[2] - ph[2] - POT_HALF_HEIGHT) < 0.006
            return bool(inside and resting and rot[2, 2] > 0.97)

        def _check_success(self) -> bool:
            gripper = self.robots[0].gripper["right"]
            released = not self._check_grasp(gripper=gripper, object_geoms=self.pot) and not self._check_grasp(gripper=gripper, object_geoms=self.bread)
            return bool(self.cooked and self.stove_off and self.bread_in_pot() and self.pot_on_plate() and released)

    return Kitchen


# D1 ranges (table-centre frame, metres): stove mildly varied at the left-back, fixed yaw; plate, pot and
# bread anywhere in the rest of the reachable table (non-overlapping), free yaw.
STOVE_RANGE = ([0.06, 0.10], [0.15, 0.19])
ITEM_RANGE = ([-0.16, 0.12], [-0.26, 0.07])
PLACEMENT_ATTEMPTS = 20


def _kitchen_env():
    return kitchen_class(), base_kwargs()


# -- expert --------------------------------------------------------------------------------------------
def _stove_point(s, local) -> np.ndarray:
    body = s.model.body("stove_root").id
    rot = s.data.xmat[body].reshape(3, 3)
    return s.data.xpos[body] + rot @ np.asarray(local, float)


def _switch(env, turn_on: bool, first_index: int) -> list:
    """Closed fingers come down beside the knob and push it along its track to the other end."""
    from afp.sim.experts import CLOSE, Phase

    k = KITCHEN
    kz = k["stove_half"][2] * 2 - k["stove_base_half_height"] + 0.003 + k["knob_half"][2]  # knob centre over the root
    side = k["knob_half"][1] + 0.022  # eef centre this far from the knob's centre: fingers clear of it
    if turn_on:
        # push a centimetre past the knob's end stop, so the fingers keep pressing until the joint is there
        start_y, end_y = k["knob_y_off"] - side, k["knob_y_off"] + k["knob_travel"] - side + 0.01
        done = lambda s: env.knob_position > k["knob_travel"] - 0.004  # noqa: E731
        ok = lambda s: env.stove_on  # noqa: E731
    else:
        start_y, end_y = k["knob_y_off"] + k["knob_travel"] + side, k["knob_y_off"] + side - 0.01
        done = lambda s: env.knob_position < 0.004  # noqa: E731
        ok = lambda s: env.stove_off  # noqa: E731
    z = kz + 0.004
    name = "on" if turn_on else "off"
    return [
        Phase(f"switch_{name}_above", lambda s: _stove_point(s, (k["knob_x"], start_y, z + 0.08)), CLOSE, tol=0.015, max_steps=100),
        Phase(f"switch_{name}_down", lambda s: _stove_point(s, (k["knob_x"], start_y, z)), CLOSE, tol=0.008, max_steps=50, speed=0.3),
        Phase(f"switch_{name}_push", lambda s: _stove_point(s, (k["knob_x"], end_y, z)), CLOSE, tol=0.004, max_steps=80, speed=0.25,
              done_when=done, verify=ok, retry_from=first_index),
        Phase(f"switch_{name}_retreat", None, CLOSE, offset=(0.0, 0.0, 0.06), tol=0.02, max_steps=30),
    ]  # fmt: skip


def _handle_point(s) -> np.ndarray:
    body = s.model.body("pot_root").id
    rot = s.data.xmat[body].reshape(3, 3)
    return s.data.xpos[body] + rot @ np.array([KITCHEN["handle_x"] + 0.005, 0.0, HANDLE_Z])


def _across_handle(s) -> float:
    """Eef yaw that closes the fingers across the handle bar (of the two, the one nearest the wrist's home)."""
    from afp.sim.experts import nearest_symmetric_yaw
    finger = s.body_yaw("pot_root") + np.pi / 2
    return nearest_symmetric_yaw(finger - (s.finger_axis_yaw - s.eef_yaw), PANDA_START_YAW, np.pi)


def _kitchen_expert(sim):
    from afp.sim.experts import PhaseMachine, box_grasp_yaw, pick_and_place
    env = sim.env
    pot = lambda s: s.body_pos("pot_root")  # noqa: E731
    bread = lambda s: s.body_pos("bread_main")  # noqa: E731
    on_burner = lambda s: env.burner_top() + np.array([0.0, 0.0, POT_HALF_HEIGHT + 0.004])  # noqa: E731
    plate_h = KITCHEN["plate_half"][2]
    on_plate = lambda s: s.body_pos("serving_main") + np.array([0.0, 0.0, plate_h + POT_HALF_HEIGHT + 0.004])  # noqa: E731
    # the bread leaves the fingers with its bottom just above the pot's rim
    into_pot = lambda s: pot(s) + np.array([0.0, 0.0, POT_HALF_HEIGHT + KITCHEN["bread_half"][2] + 0.01])  # noqa: E731

    phases = _switch(env, True, 0)
    phases += pick_and_place(_handle_point, pot, on_burner, grasp_yaw=_across_handle, lift=0.08, release_above=0.0, first_index=len(phases))
    bread_yaw = box_grasp_yaw("bread_main", ("pot_root", "serving_main", "stove_root"), home_yaw=PANDA_START_YAW)
    phases += pick_and_place(bread, bread, into_pot, grasp_yaw=bread_yaw, lift=0.12, release_above=0.0, first_index=len(phases))
    phases += pick_and_place(_handle_point, pot, on_plate, grasp_yaw=_across_handle, lift=0.08, release_above=0.0, first_index=len(phases))
    phases += _switch(env, False, len(phases))
    return PhaseMachine(phases)


TASK = TaskSpec(
    name="kitchen_d1",
    title="Kitchen D1",
    instruction="turn on the stove, put the pot on it, put the bread in the pot, serve the pot, and turn off the stove",
    horizon=1100,
    relevant_prefixes=("stove_", "pot_", "bread_", "serving_"),
    keepout_bodies=("stove_root", "pot_root", "bread_main", "serving_main"),
    exclude_distractors=("BreadObject",),  # a second loaf would make "the bread" ambiguous
    env_factory=_kitchen_env,
    expert_factory=_kitchen_expert,
    init_distribution=(
        f"stove x in {STOVE_RANGE[0]}, y in {STOVE_RANGE[1]} m (fixed yaw, switch off); serving plate, pot and bread "
        f"each x in {ITEM_RANGE[0]}, y in {ITEM_RANGE[1]} m (non-overlapping), yaw uniform"
    ),
)

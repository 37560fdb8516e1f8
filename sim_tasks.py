"""sim_tasks.py -- a MuJoCo pick-and-place benchmark with compositional (OOD) splits.

LIBERO and LIBERO-OOD in miniature, small enough for a laptop CPU: a floating parallel-jaw gripper
(0-70 mm, like the AgileX PIPER's) in end-effector space over a table with objects, receptacles
(plate, bowl, tray, basket, mat) and a wooden shelf.

Suites mirror the paper's Table 1 (section 4.1): spatial, goal, object, long (in distribution),
spatial_val / goal_val (every choice) and spatial_ood / goal_ood (the test), pairs of trained
sub-tasks that training never pairs; one scene per suite, as in LIBERO (README, "The benchmark").

    python sim_tasks.py list                          # tasks by suite (--json for machines)
    python sim_tasks.py render --task goal/0 --out scene.png     # both camera views, side by side
    python sim_tasks.py demos --out data/demos --episodes 30     # scripted expert demos
    python sim_tasks.py bench                          # env steps/s, expert success, demo cost

The evaluation harness at the end (rollout, evaluate, paraphrase) runs any BatchPolicy in threads.

Conventions (used everywhere in this project):
    positions in metres in the world frame (table top at z = 0, +y away from the front camera),
    angles in radians, roll-pitch-yaw (XYZ extrinsic); rpy = 0 is the gripper pointing down;
    action (7,) = [dx, dy, dz, droll, dpitch, dyaw, grip]: a delta per control step (20 Hz);
    grip = GRIPPER_OPEN (-1) or GRIPPER_CLOSE (+1), LIBERO's polarity, thresholded at 0.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
import zipfile
import zlib
import struct
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
    os.environ["MUJOCO_GL"] = "egl"  # headless default; set MUJOCO_GL yourself to override
# Mesa renders small images faster in the calling thread, pixel for pixel the same (README, Speed)
os.environ.setdefault("LP_NUM_THREADS", "0")
THREADED_GL = os.environ.get("MUJOCO_GL") in ("egl", "osmesa")   # contexts usable in any thread
import mujoco  # noqa: E402  (after MUJOCO_GL is chosen)
import numpy as np  # noqa: E402

# ----------------------------------------------------------------------------------------------
# Constants
# ----------------------------------------------------------------------------------------------
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0   # action[6] polarity, as in LIBERO
MAX_OPENING = 0.07                        # m, finger opening fully open (PIPER: 0-70 mm)
CONTROL_DT = 0.05                         # s per control step (20 Hz)
PHYSICS_DT = 0.002                        # s per physics step; 25 of them per control step
MAX_DPOS = 0.025                          # m per control step, actions are clipped to this
MAX_DROT = 0.1                            # rad per control step
WORKSPACE_LO = np.array([-0.22, -0.2, 0.005])   # m, the hand target is kept inside this box
WORKSPACE_HI = np.array([0.22, 0.2, 0.3])
HOME = np.array([0.0, -0.02, 0.12])       # m, end-effector start position (before jitter)
EE_OFFSET = np.array([0.0, 0.0, -0.062])   # m, the end-effector point (between the fingertips) in the hand frame
DEFAULT_IMAGE_SIZE = 64
PHASES = ("approach", "grasp", "transport", "lower", "retreat")  # expert phase ids 0..4

# ----------------------------------------------------------------------------------------------
# Objects, receptacles and scenes
# ----------------------------------------------------------------------------------------------
# Graspable objects: name -> (MJCF geom type, size, rgba). Half-sizes in metres; all are 4-4.4 cm
# across the fingers so the 70 mm gripper closes on them with margin.
OBJECT_SHAPES = {
    "cube":     ("box", (0.021, 0.021, 0.021)),
    "cylinder": ("cylinder", (0.02, 0.025)),
    "block":    ("box", (0.019, 0.019, 0.032)),
}
COLOURS = {
    "red": (0.85, 0.1, 0.1, 1), "blue": (0.1, 0.3, 0.95, 1), "green": (0.1, 0.7, 0.2, 1),
    "yellow": (0.95, 0.85, 0.1, 1), "purple": (0.6, 0.2, 0.8, 1), "orange": (1.0, 0.5, 0.05, 1),
}
# Receptacles: name -> (phrase preposition, half extent in xy used by the success test, rgba)
RECEPTACLES = {
    "plate":  ("on", 0.045, (0.95, 0.95, 0.95, 1)),
    "bowl":   ("in", 0.042, (0.95, 0.55, 0.45, 1)),
    "tray":   ("in", 0.048, (0.25, 0.25, 0.3, 1)),
    "basket": ("in", 0.052, (0.65, 0.45, 0.2, 1)),
    "mat":    ("on", 0.045, (0.2, 0.5, 0.55, 1)),
}
OUTCOMES = ("success", "no grasp", "wrong object", "wrong receptacle", "still held", "dropped")
DEMO_ACTION_NOISE = 0.006  # m, std of the expert's executed-motion perturbation in demos (run_expert)
NOISE_FADE = 0.03         # m from a waypoint over which that perturbation fades to zero
DEMO_ARRIVAL_KICK = 0.1   # m, the longest push off the receptacle on arrival in demos (run_expert)
ARRIVAL_MIN, ARRIVAL_STEPS = 0.04, 4   # m, steps: the shortest arrival kick, its length
LIFTED = 0.03             # m above its resting height: the object counts as picked up
SHELF_HALF = (0.045, 0.045, 0.01)   # the wooden shelf: a landmark low enough to carry over


@dataclass(frozen=True)
class Item:
    """One thing on the table. Objects are free bodies; receptacles and the shelf are static."""
    name: str                 # body name in MJCF, e.g. "red_cube" or "cube_on_shelf"
    kind: str                 # "object", "receptacle" or "shelf"
    xy: tuple[float, float]   # nominal position (m); each episode adds jitter
    shape: str = ""           # object shape key of OBJECT_SHAPES, or receptacle key
    colour: str = ""          # object colour key of COLOURS
    phrase: str = ""          # how instructions name it, e.g. "the red cube on the wooden shelf"


def _obj(name, xy, colour, shape, phrase=None):
    return Item(name, "object", xy, shape, colour, phrase or f"the {colour} {shape}")


def _rec(name, xy):
    return Item(name, "receptacle", xy, name, "", f"the {name}")


# The scenes: one fixed layout per suite family, as in LIBERO. The front camera looks along +y.
SCENES = {
    # Five identical red cubes told apart by where they stand (LIBERO-Spatial); a cube between
    # two receptacles sits on their y axis, as the fingers close along x.
    "spatial": (
        Item("shelf", "shelf", (0.0, 0.085), phrase="the wooden shelf"),
        _obj("cube_on_shelf", (0.0, 0.085), "red", "cube", "the red cube on the wooden shelf"),
        _obj("cube_behind", (0.0, 0.175), "red", "cube", "the red cube behind the wooden shelf"),
        _obj("cube_front", (0.0, -0.01), "red", "cube", "the red cube in front of the wooden shelf"),
        _obj("cube_left", (-0.13, 0.0575), "red", "cube", "the red cube between the plate and the bowl"),
        _obj("cube_right", (0.13, 0.055), "red", "cube", "the red cube between the tray and the basket"),
        _rec("plate", (-0.13, 0.16)), _rec("bowl", (-0.13, -0.045)),
        _rec("tray", (0.13, 0.16)), _rec("basket", (0.13, -0.05)), _rec("mat", (0.0, -0.1)),
    ),
    # Distinct objects in a column and between the receptacles (LIBERO-Goal).
    "goal": (
        _obj("red_cube", (0.0, -0.005), "red", "cube"),
        _obj("blue_cylinder", (0.0, 0.075), "blue", "cylinder"),
        _obj("green_block", (0.0, 0.155), "green", "block"),
        _obj("yellow_cube", (-0.13, 0.06), "yellow", "cube"),
        _obj("orange_cylinder", (0.13, 0.055), "orange", "cylinder"),
        _rec("plate", (-0.13, -0.03)), _rec("bowl", (-0.13, 0.15)),
        _rec("tray", (0.13, -0.04)), _rec("basket", (0.13, 0.15)), _rec("mat", (0.0, -0.1)),
    ),
    # Several objects, one basket (LIBERO-Object).
    "object": (
        _obj("yellow_cube", (-0.11, -0.06), "yellow", "cube"),
        _obj("purple_cylinder", (0.0, -0.07), "purple", "cylinder"),
        _obj("orange_block", (0.11, -0.06), "orange", "block"),
        _rec("basket", (0.0, 0.075)),
    ),
    # Two pick-and-places in one instruction (LIBERO-Long), basket to the side.
    "long": (
        _obj("yellow_cube", (-0.1, 0.06), "yellow", "cube"),
        _obj("purple_cylinder", (-0.1, -0.06), "purple", "cylinder"),
        _obj("orange_block", (0.02, -0.07), "orange", "block"),
        _rec("basket", (0.1, 0.04)),
    ),
}
OBJECT_JITTER = 0.015     # m, uniform +- per axis per episode (LIBERO's initial states move ~cm)
RECEPTACLE_JITTER = 0.01  # m
HAND_JITTER = 0.02        # m


# ----------------------------------------------------------------------------------------------
# Task table
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """A task: an instruction in LIBERO's phrasing, a scene, and the pick-and-places that solve it."""
    suite: str                          # one of SUITES
    index: int                          # position in its suite; the task id is f"{suite}/{index}"
    scene: str                          # key of SCENES
    instruction: str
    steps: tuple[tuple[str, str], ...]  # (object body, receptacle body) per pick-and-place, in order

    @property
    def id(self) -> str:
        return f"{self.suite}/{self.index}"

    @property
    def max_steps(self) -> int:
        """Episode limit: about twice the expert's length, as LIBERO's limits are."""
        return 160 * len(self.steps)


def _items(scene: str) -> dict[str, Item]:
    return {it.name: it for it in SCENES[scene]}


def subtask_instructions(task: Task) -> list[str]:
    """Ground-truth sub-instructions: ['pick up X', 'place it on Y', ...] (location qualifiers only
    in the pick, where they say which object; the place names only the target)."""
    items, out = _items(task.scene), []
    for obj, rec in task.steps:
        o, r = items[obj], items[rec]
        out += [f"pick up {o.phrase}",
                f"place it {RECEPTACLES[r.shape][0]} {r.phrase}"]
    return out


def _pick_place(suite, i, scene, obj, rec, style):
    items = _items(scene)
    o, r = items[obj], items[rec]
    prep = RECEPTACLES[r.shape][0]
    text = (f"pick up {o.phrase} and place it {prep} {r.phrase}" if style == "pick"
            else f"put {o.phrase} {prep} {r.phrase}")
    return Task(suite, i, scene, text, ((obj, rec),))


def paraphrase(task: Task) -> str:
    """A one pick-and-place task's instruction in LIBERO's other phrasing ('put X on Y' <->
    'pick up X and place it on Y'); training has every word of both."""
    if len(task.steps) != 1:
        raise ValueError(f"{task.id}: only a one pick-and-place task has another phrasing")
    other = "put" if task.instruction.startswith("pick up ") else "pick"
    return _pick_place(task.suite, task.index, task.scene, *task.steps[0], other).instruction


def _both(suite, i, scene, obj_a, obj_b, rec):
    items = _items(scene)
    r = items[rec]
    text = f"put both {items[obj_a].phrase} and {items[obj_b].phrase} {RECEPTACLES[r.shape][0]} {r.phrase}"
    return Task(suite, i, scene, text, ((obj_a, rec), (obj_b, rec)))


def _suite(suite, scene, combos, style):
    return tuple(_pick_place(suite, i, scene, o, r, style) for i, (o, r) in enumerate(combos))


# Pairs split by Latin diagonal d (start i -> receptacle (i + d) % 5; README, "The benchmark"):
# 0-1 train (each start to two receptacles, each receptacle from two starts), 2 val (every
# choice), 3 ood (the test, once per final model), 4 HELD_OUT (never used here).
STARTS = {"spatial": ("cube_on_shelf", "cube_front", "cube_left", "cube_right", "cube_behind"),
          "goal": ("red_cube", "blue_cylinder", "green_block", "yellow_cube", "orange_cylinder")}
TARGETS = {"spatial": ("plate", "bowl", "tray", "basket", "mat"),
           "goal": ("bowl", "tray", "plate", "basket", "mat")}
DIAGONALS = {"train": (0, 1), "val": (2,), "ood": (3,), "held_out": (4,)}
SPLITS = {scene: {split: [(start, TARGETS[scene][(i + d) % 5])
                          for d in ds for i, start in enumerate(STARTS[scene])]
                  for split, ds in DIAGONALS.items()} for scene in STARTS}
HELD_OUT = {scene: SPLITS[scene].pop("held_out") for scene in STARTS}   # out of every suite
STYLE = {"spatial": "pick", "goal": "put"}   # how each scene's instructions are phrased
TASKS: dict[str, tuple[Task, ...]] = {
    **{scene: _suite(scene, scene, SPLITS[scene]["train"], STYLE[scene]) for scene in SPLITS},
    "object": _suite("object", "object", [("yellow_cube", "basket"), ("purple_cylinder", "basket"),
                                          ("orange_block", "basket")], "pick"),
    "long": (_both("long", 0, "long", "yellow_cube", "purple_cylinder", "basket"),
             _both("long", 1, "long", "orange_block", "yellow_cube", "basket")),
    **{f"{scene}_{split}": _suite(f"{scene}_{split}", scene, SPLITS[scene][split], STYLE[scene])
       for split in ("val", "ood") for scene in SPLITS},
}
SUITES = tuple(TASKS)
TRAIN_SUITES = ("spatial", "goal", "object", "long")
VAL_SUITES = ("spatial_val", "goal_val")
OOD_SUITES = ("spatial_ood", "goal_ood")


def all_tasks(suites=SUITES) -> list[Task]:
    return [t for s in suites for t in TASKS[s]]


def get_task(task_id: str) -> Task:
    """'goal/1' -> Task. Raises ValueError naming the valid choices."""
    suite, _, idx = task_id.partition("/")
    if suite not in TASKS:
        raise ValueError(f"unknown suite {suite!r}; choose from {', '.join(SUITES)}")
    n = len(TASKS[suite])
    if not idx.isdigit() or int(idx) >= n:
        raise ValueError(f"unknown task {task_id!r}; {suite} has tasks {suite}/0 .. {suite}/{n - 1}")
    return TASKS[suite][int(idx)]


def parse_suites(text: str) -> tuple[str, ...]:
    """'spatial,goal' or 'all' / 'train' / 'val' / 'ood' -> suite names, with a clear error."""
    groups = {"all": SUITES, "train": TRAIN_SUITES, "val": VAL_SUITES, "ood": OOD_SUITES}
    out = []
    if not text.strip():
        raise ValueError("--suites '': name at least one suite, or all / train / val / ood")
    for name in filter(None, (s.strip() for s in text.split(","))):
        if name in groups:
            out += groups[name]
        elif name in TASKS:
            out.append(name)
        else:
            raise ValueError(f"unknown suite {name!r}; choose from {', '.join(SUITES)} "
                             f"or all, train, val, ood")
    return tuple(dict.fromkeys(out))


# ----------------------------------------------------------------------------------------------
# MJCF: the scene as inline XML
# ----------------------------------------------------------------------------------------------
# What makes grasps hold (each one matters): the hand is a free body with gravity compensation,
# welded to a mocap target that moves in small increments over the physics sub-steps (fingers on a
# mocap body itself have zero velocity, so friction never drags an object along); the two fingers
# are coupled by a joint equality and driven by one position actuator with a force limit whose
# closed target (0) lies past any object, so it keeps squeezing; condim 4, friction 1.5, elliptic
# cones, impratio 10 and the implicitfast integrator keep the contact from creeping.
FLOOR_TOP = {"plate": 0.008, "bowl": 0.006, "tray": 0.006, "basket": 0.006, "mat": 0.004}  # m, where objects rest
SHELF_TOP = 2 * SHELF_HALF[2]
FINGER_TRAVEL = MAX_OPENING / 2           # m per finger


def _receptacle_xml(item: Item) -> str:
    kind, (x, y), rgba = item.shape, item.xy, " ".join(map(str, RECEPTACLES[item.shape][2]))
    floor = FLOOR_TOP[kind]
    if kind == "plate":
        geoms = [f'<geom type="cylinder" size="0.045 {floor / 2}" pos="0 0 {floor / 2}" rgba="{rgba}"/>']
    elif kind == "mat":   # a flat square
        geoms = [f'<geom type="box" size="0.05 0.05 {floor / 2}" pos="0 0 {floor / 2}" rgba="{rgba}"/>']
    elif kind == "bowl":  # a disc and a ring of 10 wall segments
        geoms = [f'<geom type="cylinder" size="0.045 {floor / 2}" pos="0 0 {floor / 2}" rgba="{rgba}"/>']
        for k in range(10):
            a = 2 * np.pi * k / 10
            geoms.append(f'<geom type="box" size="0.004 0.0145 0.012" pos="{0.047 * np.cos(a):.4f} '
                         f'{0.047 * np.sin(a):.4f} 0.012" euler="0 0 {a:.4f}" rgba="{rgba}"/>')
    else:                 # tray and basket: a floor and four low walls
        h, wall = RECEPTACLES[kind][1] + 0.006, 0.012 if kind == "tray" else 0.016
        geoms = [f'<geom type="box" size="{h} {h} {floor / 2}" pos="0 0 {floor / 2}" rgba="{rgba}"/>']
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            size = f"0.003 {h} {wall}" if sx else f"{h} 0.003 {wall}"
            geoms.append(f'<geom type="box" size="{size}" pos="{sx * h} {sy * h} {wall}" rgba="{rgba}"/>')
    return f'<body name="{item.name}" pos="{x} {y} 0">{"".join(geoms)}</body>'


def _object_xml(item: Item) -> str:
    gtype, size = OBJECT_SHAPES[item.shape]
    rgba = " ".join(map(str, COLOURS[item.colour]))
    return (f'<body name="{item.name}" pos="{item.xy[0]} {item.xy[1]} 0.1"><freejoint/>'
            f'<geom type="{gtype}" size="{" ".join(map(str, size))}" rgba="{rgba}" mass="0.05" '
            f'condim="4" friction="1.5 0.02 0.002"/></body>')


def scene_xml(scene: str, image_size: int = DEFAULT_IMAGE_SIZE) -> str:
    """The MJCF of one scene. The offscreen buffer is the image size, with no multisampling and
    no shadows: rendering at 64x64 then costs well under a millisecond per camera."""
    items = SCENES[scene]
    bodies = []
    for it in items:
        if it.kind == "object":
            bodies.append(_object_xml(it))
        elif it.kind == "receptacle":
            bodies.append(_receptacle_xml(it))
        else:
            hx, hy, hz = SHELF_HALF
            bodies.append(f'<body name="{it.name}" pos="{it.xy[0]} {it.xy[1]} 0"><geom type="box" '
                          f'size="{hx} {hy} {hz}" pos="0 0 {hz}" rgba="0.55 0.35 0.18 1"/></body>')
    hx, hy, hz = HOME - EE_OFFSET
    f = FINGER_TRAVEL
    return f"""
<mujoco model="acvla_{scene}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.01"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <default>
    <geom solref="0.004 1"/>
  </default>
  <worldbody>
    <light pos="0 -0.3 1.0" dir="0 0.3 -1" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="table" type="box" size="0.25 0.21 0.02" pos="0 0 -0.02" rgba="0.72 0.72 0.68 1"/>
    <camera name="third" pos="0 -0.2 0.5" xyaxes="1 0 0 0 0.883 0.470" fovy="39"/>
    {"".join(bodies)}
    <body name="target" mocap="true" pos="{hx} {hy} {hz}"/>
    <body name="hand" pos="{hx} {hy} {hz}" gravcomp="1">
      <freejoint name="hand"/>
      <geom name="palm" type="box" size="0.045 0.016 0.012" rgba="0.15 0.15 0.17 1" mass="0.4"/>
      <camera name="wrist" pos="0 -0.026 -0.016" xyaxes="1 0 0 0 0.97 0.24" fovy="75"/>
      <site name="ee" pos="0 0 -0.062" size="0.004" group="5"/>
      <body name="finger_l" pos="0 0 -0.045" gravcomp="1">
        <joint name="finger_l" type="slide" axis="1 0 0" range="0 {f}" damping="2"/>
        <geom name="finger_l" type="box" size="0.006 0.012 0.025" pos="0.006 0 0" mass="0.02"
              rgba="0.8 0.8 0.82 1" condim="4" friction="1.5 0.02 0.002"/>
      </body>
      <body name="finger_r" pos="0 0 -0.045" gravcomp="1">
        <joint name="finger_r" type="slide" axis="-1 0 0" range="0 {f}" damping="2"/>
        <geom name="finger_r" type="box" size="0.006 0.012 0.025" pos="-0.006 0 0" mass="0.02"
              rgba="0.8 0.8 0.82 1" condim="4" friction="1.5 0.02 0.002"/>
      </body>
    </body>
  </worldbody>
  <equality>
    <weld body1="target" body2="hand" solref="0.01 1"/>
    <joint joint1="finger_r" joint2="finger_l" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    <position name="fingers" joint="finger_l" kp="400" ctrlrange="0 {f}" forcerange="-25 25"/>
  </actuator>
</mujoco>"""


# ----------------------------------------------------------------------------------------------
# Environment
# ----------------------------------------------------------------------------------------------
def rpy_to_mat(rpy: np.ndarray) -> np.ndarray:
    """Roll-pitch-yaw (XYZ extrinsic, rad) -> rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll)."""
    (cr, cp, cy), (sr, sp, sy) = np.cos(rpy), np.sin(rpy)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def mat_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of rpy_to_mat (pitch in [-pi/2, pi/2])."""
    return np.array([np.arctan2(R[2, 1], R[2, 2]), -np.arcsin(np.clip(R[2, 0], -1, 1)),
                     np.arctan2(R[1, 0], R[0, 0])])


def observation_spec(image_size: int = DEFAULT_IMAGE_SIZE) -> dict:
    """The observation contract: key -> (dtype, shape)."""
    S = image_size
    return {"third": (np.uint8, (S, S, 3)),    # third-person RGB, front camera over the table
            "wrist": (np.uint8, (S, S, 3)),    # wrist-camera RGB, looking down between the fingers
            "ee_pose": (np.float32, (6,)),     # end-effector xyz (m) + rpy (rad), world frame
            "gripper": (np.float32, ())}       # finger opening (m): 0 closed .. 0.07 open


class TaskEnv:
    """One task's scene: reset(seed) -> obs, step(action) -> (obs, success, done), success()."""

    def __init__(self, task: Task | str, image_size: int = DEFAULT_IMAGE_SIZE):
        self.task = get_task(task) if isinstance(task, str) else task
        if not isinstance(image_size, int) or not 16 <= image_size <= 512:
            raise ValueError(f"image size must be an integer in 16..512, got {image_size!r}")
        self.image_size = image_size
        self.model = mujoco.MjModel.from_xml_string(scene_xml(self.task.scene, image_size))
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, image_size, image_size)
        self.items = _items(self.task.scene)
        m = self.model
        self._ee = m.site("ee").id
        self._hand = m.body("hand").id
        self._hand_q = m.joint("hand").qposadr[0]
        self._fingers = [m.joint(n).qposadr[0] for n in ("finger_l", "finger_r")]
        self._finger_geoms = {m.geom("finger_l").id, m.geom("finger_r").id}
        self._nominal = {n: m.body(n).pos.copy() for n, it in self.items.items() if it.kind != "object"}
        self._obj_q = {n: m.joint(m.body(n).jntadr[0]).qposadr[0]
                       for n, it in self.items.items() if it.kind == "object"}
        self._obj_geom = {n: m.body(n).geomadr[0] for n in self._obj_q}
        self.max_steps = self.task.max_steps
        self.steps = 0
        self.ee_target = HOME.copy()   # m, where the actions have steered the end effector so far
        self._target_rpy = np.zeros(3)

    # -- reset ------------------------------------------------------------------------------------
    def reset(self, seed: int) -> dict:
        """Lay out the scene with this seed's jitter (same seed, same episode) and return obs."""
        rng = np.random.default_rng(seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for name, pos in self._nominal.items():           # static things: move the body itself
            m.body(name).pos[:2] = pos[:2] + rng.uniform(-RECEPTACLE_JITTER, RECEPTACLE_JITTER, 2)
        shelf = m.body("shelf").pos if "shelf" in self._nominal else None
        for name, adr in self._obj_q.items():
            it = self.items[name]
            xy = np.array(it.xy) + rng.uniform(-OBJECT_JITTER, OBJECT_JITTER, 2)
            z = self.half_height(name)
            if shelf is not None and np.abs(np.array(it.xy) - self._nominal["shelf"][:2]).max() < 1e-6:
                xy = shelf[:2] + rng.uniform(-0.008, 0.008, 2)   # stays on the shelf top
                z += SHELF_TOP
            yaw = rng.uniform(-0.2, 0.2)
            d.qpos[adr:adr + 7] = [*xy, z + 0.001, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        self.ee_target = HOME + rng.uniform(-HAND_JITTER, HAND_JITTER, 3)   # ee target
        self._target_rpy = np.zeros(3)
        d.mocap_pos[0] = self.ee_target - EE_OFFSET
        d.qpos[self._hand_q:self._hand_q + 3] = d.mocap_pos[0]
        for q in self._fingers:
            d.qpos[q] = FINGER_TRAVEL
        d.ctrl[0] = FINGER_TRAVEL
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, nstep=25)                     # let objects settle onto the table
        self.steps = 0
        self._rest_z = {n: d.body(n).xpos[2] for n in self._obj_q}
        self._max_lift = dict.fromkeys(self._obj_q, 0.0)
        return self.observe()

    # -- step -------------------------------------------------------------------------------------
    def step(self, action, render: bool = True) -> tuple[dict, bool, bool]:
        """Apply one 7-D action (clipped to MAX_DPOS / MAX_DROT) over 25 physics steps ->
        (obs, success, done). render=False leaves the images out of obs (a policy that will not
        look at them); done also when an object of the task has fallen off the table."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 7 finite numbers [dx dy dz droll dpitch dyaw grip], got {action!r}")
        m, d = self.model, self.data
        self.ee_target = np.clip(self.ee_target + np.clip(a[:3], -MAX_DPOS, MAX_DPOS), WORKSPACE_LO, WORKSPACE_HI)
        self._target_rpy = self._target_rpy + np.clip(a[3:6], -MAX_DROT, MAX_DROT)
        R = rpy_to_mat(self._target_rpy)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, R.reshape(-1))
        d.mocap_quat[0] = quat
        hand_start, hand_end = d.mocap_pos[0].copy(), self.ee_target - R @ EE_OFFSET  # ee -> hand
        d.ctrl[0] = 0.0 if a[6] > 0 else FINGER_TRAVEL     # closed target lies past any object
        n_sub = round(CONTROL_DT / PHYSICS_DT)
        for k in range(1, 6):                              # move the weld target in 5 increments
            d.mocap_pos[0] = hand_start + (hand_end - hand_start) * k / 5
            mujoco.mj_step(m, d, nstep=n_sub // 5)
        self.steps += 1
        for n, z0 in self._rest_z.items():               # for outcome(): what was picked up
            self._max_lift[n] = max(self._max_lift[n], d.body(n).xpos[2] - z0)
        success = self.success()
        lost = any(d.body(o).xpos[2] < -0.03 for o, _ in self.task.steps)   # it cannot come back
        return self.observe(render), success, success or lost or self.steps >= self.max_steps

    # -- observe ----------------------------------------------------------------------------------
    def render(self, camera: str) -> np.ndarray:
        self.renderer.update_scene(self.data, camera=camera)
        return self.renderer.render()                      # (S, S, 3) uint8, a fresh array

    def observe(self, render: bool = True) -> dict:
        """The observation dict; see observation_spec(). render=False: no images."""
        d = self.data
        pose = np.concatenate([d.site_xpos[self._ee], mat_to_rpy(d.xmat[self._hand].reshape(3, 3))])
        obs = {"ee_pose": pose.astype(np.float32),
               "gripper": np.float32(sum(d.qpos[q] for q in self._fingers))}
        if render:
            obs["third"], obs["wrist"] = self.render("third"), self.render("wrist")
        return obs

    # -- task state -------------------------------------------------------------------------------
    def half_height(self, obj: str) -> float:
        gtype, size = OBJECT_SHAPES[self.items[obj].shape]
        return size[2] if gtype == "box" else size[1]

    def object_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def receptacle_pos(self, name: str) -> np.ndarray:
        return self.model.body(name).pos.copy()

    def touching_fingers(self, obj: str) -> bool:
        g, c, fingers = self._obj_geom[obj], self.data.contact, list(self._finger_geoms)
        return bool(((c.geom1 == g) & np.isin(c.geom2, fingers)
                     | (c.geom2 == g) & np.isin(c.geom1, fingers)).any())

    def in_receptacle(self, obj: str, rec: str) -> bool:
        """The object rests in/on the receptacle and the gripper has let go of it."""
        p, r = self.object_pos(obj), self.receptacle_pos(rec)
        kind = self.items[rec].shape
        half = RECEPTACLES[kind][1]
        dxy = p[:2] - r[:2]
        inside = np.hypot(*dxy) < half if kind in ("plate", "bowl") else np.abs(dxy).max() < half
        low = p[2] < FLOOR_TOP[kind] + self.half_height(obj) + 0.015
        return bool(inside and low and not self.touching_fingers(obj))

    def success(self) -> bool:
        return all(self.in_receptacle(o, r) for o, r in self.task.steps)

    def outcome(self) -> tuple[str, int]:
        """Why the episode stands where it does: (one of OUTCOMES, index of the first unfinished
        pick-and-place). 'no grasp': the object to move now was never lifted and nothing else was;
        'wrong object': another object was lifted instead; 'wrong receptacle': it rests in another
        receptacle; 'still held': it is in the fingers at the end; 'dropped': it was lifted but
        rests in no receptacle."""
        for k, (obj, rec) in enumerate(self.task.steps):
            if self.in_receptacle(obj, rec):
                continue
            done = {o for o, _ in self.task.steps[:k]}
            if self._max_lift[obj] < LIFTED:
                others = [o for o in self._obj_q if o != obj and o not in done]
                return ("wrong object" if any(self._max_lift[o] >= LIFTED for o in others)
                        else "no grasp"), k
            elsewhere = any(self.in_receptacle(obj, r) for r, it in self.items.items()
                            if it.kind == "receptacle" and r != rec)
            if elsewhere:
                return "wrong receptacle", k
            return ("still held" if self.touching_fingers(obj) else "dropped"), k
        return "success", len(self.task.steps)

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far (name -> count); empty when the physics is healthy."""
        return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(self.data.warning) if w.number}

    def close(self):
        self.renderer.close()


# ----------------------------------------------------------------------------------------------
# Scripted expert
# ----------------------------------------------------------------------------------------------
# Per pick-and-place k of a task: approach (above the object, descend), grasp (close, hold still
# while the fingers close), transport (lift, over the receptacle, descend), lower (open, hold
# still), retreat (lift). Ground-truth sub-task ids: pick k = 2k covers approach + grasp, place
# k = 2k+1 covers transport + lower; a retreat belongs to the next pick, the last one to the last
# place. Every episode varies speed, carry height, waypoint offsets and hold times.
class ScriptedExpert:
    """Privileged expert: reads true object poses from the simulator. act() -> action (7,)."""

    def __init__(self, env: TaskEnv, rng: np.random.Generator):
        self.env, self.rng = env, rng
        self.speed = MAX_DPOS * rng.uniform(0.6, 0.8)        # m per step, cruise
        self.carry_z = rng.uniform(0.10, 0.13)
        self.plan = self._make_plan()
        self.i = 0                                             # index into plan
        self.hold = 0
        self.grip = GRIPPER_OPEN
        self.phase, self.subtask = 0, 0
        self.goal_dist = 0.0                                   # m to the current waypoint; 0 in holds

    def _make_plan(self):
        """A list of (kind, phase, subtask, payload) legs: ('move', goal-fn) or ('hold', n, grip)."""
        env, rng, legs = self.env, self.rng, []
        n = len(env.task.steps)
        for k, (obj, rec) in enumerate(env.task.steps):
            off = rng.uniform(-0.003, 0.003, 2)
            dz = rng.uniform(-0.003, 0.003)
            grasp = lambda obj=obj, off=off, dz=dz: env.object_pos(obj) + np.array([*off, dz])
            above = lambda obj=obj, off=off: np.array([*(env.object_pos(obj)[:2] + off), self.carry_z])
            release_z = FLOOR_TOP[env.items[rec].shape] + env.half_height(obj) + rng.uniform(0.012, 0.02)
            roff = rng.uniform(-0.006, 0.006, 2)
            if sum(r == rec for _, r in env.task.steps) > 1:   # two objects, one receptacle: side by
                roff[1] += 0.025 * (1 if k else -1)               # side along y, clear of the fingers
            over = lambda rec=rec, roff=roff: np.array([*(env.receptacle_pos(rec)[:2] + roff), self.carry_z])
            drop = lambda rec=rec, roff=roff, z=release_z: np.array([*(env.receptacle_pos(rec)[:2] + roff), z])
            up = lambda: np.array([*env.ee_target[:2], self.carry_z])
            last = k == n - 1
            legs += [("move", 0, 2 * k, above), ("move", 0, 2 * k, grasp),
                     ("hold", 1, 2 * k, (int(rng.integers(6, 9)), GRIPPER_CLOSE)),
                     ("move", 2, 2 * k + 1, up), ("move", 2, 2 * k + 1, over), ("move", 2, 2 * k + 1, drop),
                     ("hold", 3, 2 * k + 1, (int(rng.integers(5, 8)), GRIPPER_OPEN)),
                     ("move", 4, 2 * k + 1 if last else 2 * k + 2, up)]
        return legs

    @property
    def done(self) -> bool:
        return self.i >= len(self.plan)

    def act(self) -> np.ndarray:
        """Next action; sets self.phase / self.subtask to what this action serves."""
        action = np.zeros(7)
        while not self.done:
            kind, self.phase, self.subtask, payload = self.plan[self.i]
            self.goal_dist = 0.0
            if kind == "hold":
                n, self.grip = payload
                if self.hold < n:
                    self.hold += 1
                    break
                self.hold, self.i = 0, self.i + 1
                continue
            err = payload() - self.env.ee_target
            dist = self.goal_dist = float(np.linalg.norm(err))
            if dist < 1e-3:                                  # reached: next leg
                self.i += 1
                if self.i < len(self.plan) and self.plan[self.i][0] == "move" and self.plan[self.i][3] is payload:
                    break
                continue
            step = min(dist, max(0.004, min(self.speed, 0.35 * dist)))   # slow down near goals
            action[:3] = err / dist * step
            break
        action[6] = self.grip
        return action


def run_expert(env: TaskEnv, seed: int, record: bool = True, action_noise: float = 0.0,
               arrival_kick: float = 0.0) -> dict:
    """One expert episode -> the episode dict of the demo format (see save_demo).
    action_noise (m, std per axis and step): DART (Laskey et al. 2017) kicks of the EXECUTED
    motion, while the recorded action stays the expert's reaction, so the demos show how to come
    back to the path (README); the kicks fade within NOISE_FADE of a waypoint.
    arrival_kick (m): half the places get a push of ARRIVAL_MIN .. arrival_kick, against the
    expert's pull, on arrival over the receptacle: the place comes back to it from every side."""
    obs = env.reset(seed)
    expert = ScriptedExpert(env, np.random.default_rng([seed, 1]))
    kick, arrive = np.random.default_rng([seed, 2]), np.random.default_rng([seed, 3])
    kicked, push, left = set(), np.zeros(3), 0     # arrival kicks: legs seen, m per step, steps left
    keys = ("third", "wrist", "ee_pose", "gripper")
    frames = {k: [] for k in (*keys, "actions", "phase", "subtask")}
    while not expert.done and env.steps < env.max_steps:
        action = expert.act()
        if expert.done:
            break
        if record:
            for k in keys:
                frames[k].append(obs[k])
        frames["actions"].append(action.astype(np.float32))
        frames["phase"].append(expert.phase)
        frames["subtask"].append(expert.subtask)
        executed = action.copy()
        if action_noise:
            executed[:3] += kick.normal(0.0, action_noise, 3) * min(1.0, expert.goal_dist / NOISE_FADE)
        if arrival_kick and expert.i % 8 == 4 and expert.goal_dist < NOISE_FADE \
                and expert.i not in kicked:              # plan leg 4 of 8: over the receptacle
            kicked.add(expert.i)
            if arrive.uniform() < 0.5:
                angle = arrive.uniform(0, 2 * np.pi)
                push = arrive.uniform(ARRIVAL_MIN, arrival_kick) / ARRIVAL_STEPS \
                    * np.array([np.cos(angle), np.sin(angle), 0.0])
                left = ARRIVAL_STEPS
        if left:
            executed[:3] += push
            left -= 1
        obs, _, _ = env.step(executed)
    ep = {k: np.asarray(v) for k, v in frames.items()}
    ep["meta"] = {"instruction": env.task.instruction, "task": env.task.id, "suite": env.task.suite,
                  "seed": int(seed), "image_size": env.image_size, "success": env.success(),
                  "subtasks": subtask_instructions(env.task), "phases": list(PHASES),
                  "action_noise": float(action_noise), "arrival_kick": float(arrival_kick)}
    return ep


# ----------------------------------------------------------------------------------------------
# Demo files: one compressed .npz per episode plus index.json in the folder
# ----------------------------------------------------------------------------------------------
# episode_000042.npz holds, for T control steps (observation t is taken before action t):
#   third     uint8   (T, S, S, 3)  third-person RGB
#   wrist     uint8   (T, S, S, 3)  wrist-camera RGB
#   ee_pose   float32 (T, 6)        end-effector xyz (m, world) + rpy (rad)
#   gripper   float32 (T,)          finger opening (m), 0 = closed .. 0.07 = open
#   actions   float32 (T, 7)        delta xyz (m/step), delta rpy (rad/step), gripper cmd
#                                   (GRIPPER_OPEN = -1, GRIPPER_CLOSE = +1)
#   phase     int8    (T,)          expert phase id, index into PHASES
#   subtask   int8    (T,)          index of the ground-truth sub-task the step serves
#   meta      str     ()            JSON: instruction, task, suite, seed, image_size, success,
#                                   subtasks, phases (lists of str), action_noise, arrival_kick (m)
DEMO_KEYS = {"third": np.uint8, "wrist": np.uint8, "ee_pose": np.float32, "gripper": np.float32,
             "actions": np.float32, "phase": np.int8, "subtask": np.int8}


class DemoFileError(ValueError):
    """A demo file is missing, truncated, corrupted or does not follow the format above."""


def save_demo(path: str | Path, episode: dict) -> None:
    """Write one episode atomically (temp file, then rename), so a crash never leaves half a file."""
    path = Path(path)
    arrays = {k: np.asarray(episode[k], dtype=dt) for k, dt in DEMO_KEYS.items()}
    arrays["meta"] = np.array(json.dumps(episode["meta"]))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def load_demo(path: str | Path) -> dict:
    """Read one episode written by save_demo; raise DemoFileError naming the file on any problem."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in (*DEMO_KEYS, "meta") if k not in z.files]
            if missing:
                raise DemoFileError(f"{path}: not a demo file, missing keys {missing}")
            ep = {k: z[k] for k in DEMO_KEYS}
            ep["meta"] = json.loads(str(z["meta"]))
    except DemoFileError:
        raise
    except FileNotFoundError:
        raise DemoFileError(f"{path}: no such demo file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise DemoFileError(f"{path}: corrupted or truncated demo file ({e}); delete it and "
                            f"{path.parent}/index.json and rerun the command that made the folder "
                            f"with the same flags: only missing demos are made") from None
    T = len(ep["actions"])
    for k in DEMO_KEYS:
        if len(ep[k]) != T:
            raise DemoFileError(f"{path}: '{k}' has {len(ep[k])} steps, 'actions' has {T}")
    return ep


def write_index(folder: str | Path, entries: list[dict]) -> None:
    """index.json: one entry per episode {file, task, suite, instruction, seed, steps, success}."""
    folder = Path(folder)
    tmp = folder / "index.json.tmp"
    tmp.write_text(json.dumps({"format": 1, "episodes": entries}, indent=1))
    os.replace(tmp, folder / "index.json")


def load_demo_dir(folder: str | Path) -> list[dict]:
    """Load every episode listed in folder/index.json, in index order."""
    folder = Path(folder)
    index = folder / "index.json"
    if not index.exists():
        raise DemoFileError(f"{folder}: no index.json; generate demos with "
                            f"`python sim_tasks.py demos --out {folder}`")
    try:
        entries = json.loads(index.read_text())["episodes"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DemoFileError(f"{index}: corrupted index ({e})") from None
    return [load_demo(folder / e["file"]) for e in entries]


def generate_demos(out: str | Path, suites=TRAIN_SUITES, episodes: int = 20, image_size: int = DEFAULT_IMAGE_SIZE,
                   seed: int = 0, action_noise: float = DEMO_ACTION_NOISE, arrival_kick: float = DEMO_ARRIVAL_KICK,
                   log=print) -> list[dict]:
    """Expert demos of every task of the suites into `out`, skipping files already there (an
    interrupted run resumes); seeds seed*100003 + task offset + i; failed episodes not saved."""
    if arrival_kick and not ARRIVAL_MIN <= arrival_kick <= 0.2:
        raise ValueError(f"arrival kick {arrival_kick} m: use 0 (off) or {ARRIVAL_MIN} .. 0.2 m")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = all_tasks(suites)
    entries, failed, t0, done_n = [], 0, time.time(), 0
    total = len(tasks) * episodes
    for ti, task in enumerate(tasks):
        env = None
        s, kept = seed * 100003 + ti * 1000, 0
        while kept < episodes:
            name = f"{task.suite}_{task.index}_{s:07d}.npz"
            path = out / name
            if path.exists():
                ep = load_demo(path)
            else:
                env = env or TaskEnv(task, image_size)
                ep = run_expert(env, s, action_noise=action_noise, arrival_kick=arrival_kick)
                if not ep["meta"]["success"]:
                    failed, s = failed + 1, s + 1
                    if failed > total // 10 + 5:
                        raise RuntimeError(f"the expert failed {failed} episodes; the scene is broken")
                    continue
                save_demo(path, ep)
            made = tuple(ep["meta"].get(k, 0.0) for k in ("image_size", "action_noise", "arrival_kick"))
            if made != (image_size, action_noise, arrival_kick):
                raise DemoFileError(f"{path}: made with (px, action noise, arrival kick) {made}, asked for "
                                    f"{(image_size, action_noise, arrival_kick)}; use another --out folder")
            entries.append({"file": name, "task": task.id, "suite": task.suite, "seed": s,
                            "instruction": task.instruction, "steps": int(len(ep["actions"])),
                            "success": True})
            kept, s, done_n = kept + 1, s + 1, done_n + 1
            if done_n % 10 == 0 or done_n == total:
                rate = done_n / (time.time() - t0)
                log(f"demos {done_n}/{total}  {rate:.1f} ep/s  ETA {(total - done_n) / rate:.0f}s")
        if env is not None:
            env.close()
    write_index(out, entries)
    if failed:
        log(f"expert failures skipped: {failed}")
    return entries


# ----------------------------------------------------------------------------------------------
# Evaluation harness (paper Table 1 layout): any policy with reset() and act_batch()
# ----------------------------------------------------------------------------------------------
class BatchPolicy(Protocol):
    """What the harness needs of a policy (acvla.Policy is one)."""

    image_size: int                              # side S of the square images it reads

    def reset(self, episode_seeds: list[int]) -> None:
        """Start one episode per seed (e.g. empty action queues, fresh noise)."""

    def act_batch(self, obs: list[dict], instructions: list[str],
                  episodes: list[int]) -> np.ndarray:
        """(B,) observation dicts and instructions of the episodes (indices into the reset
        seeds) that are still running -> one action (B, 7) each."""

    def needs_images(self, episode: int) -> bool:
        """Will the next act_batch look at this episode's images? (False: not rendered)"""


class EnvPool:
    """n TaskEnvs of one task, each in its own thread (its GL context's), stepping in parallel
    (MuJoCo releases the GIL); with a windowing GL (glfw) one by one in the caller's thread."""

    def __init__(self, task_id: str, n: int, image_size: int, threaded: bool = THREADED_GL):
        self.workers = [ThreadPoolExecutor(1) for _ in range(n)] if threaded else []
        self.envs = [None] * n
        try:
            self.envs = self.run([lambda _: TaskEnv(task_id, image_size)] * n)
        except Exception:                            # e.g. no OpenGL: one error, no thread left
            self.close()
            raise

    def run(self, jobs: list, rows: list[int] | None = None) -> list:
        """jobs[k](env of rows[k]) for every k, each in its env's thread -> results in order."""
        rows = list(range(len(jobs))) if rows is None else rows
        if not self.workers:
            return [job(self.envs[r]) for job, r in zip(jobs, rows)]
        futures = [self.workers[r].submit(job, self.envs[r]) for job, r in zip(jobs, rows)]
        return [f.result() for f in futures]

    def close(self) -> None:
        built = [r for r, env in enumerate(self.envs) if env is not None]
        self.run([lambda env: env.close()] * len(built), built)
        for w in self.workers:
            w.shutdown()


HELD_BELOW = 0.06   # m: a finger opening below this holds an object (fully open is 0.07)


def rollout(policy: BatchPolicy, task_id: str, seeds: list[int], parallel: int = 10,
            place_instruction: str | None = None, swap_after: int = 10,
            instruction: str | None = None) -> list[tuple[str, int]]:
    """One episode per seed -> TaskEnv.outcome() of each; `parallel` episodes in lockstep (the
    policy runs batched, the envs in parallel), told `instruction` (default: the task's). With
    place_instruction, an episode is told it instead once its fingers have been closed for
    swap_after steps."""
    pool = EnvPool(task_id, min(parallel, len(seeds)), policy.image_size)
    try:
        instruction, results = instruction or get_task(task_id).instruction, []
        for g in range(0, len(seeds), parallel):
            group = seeds[g:g + parallel]
            obs = pool.run([lambda env, s=s: env.reset(s) for s in group])
            policy.reset(group)
            live = list(range(len(group)))
            closed_for = [0] * len(group)       # steps with closed fingers; latched once swapped
            while live:
                told = [place_instruction if place_instruction and closed_for[i] >= swap_after
                        else instruction for i in live]
                actions = policy.act_batch([obs[i] for i in live], told, live)
                render = [policy.needs_images(i) for i in live]
                steps = pool.run([lambda env, a=a, r=r: env.step(a, render=r)
                                  for a, r in zip(actions, render)], live)
                for i, (o, _, done) in zip(list(live), steps):
                    obs[i] = o
                    held = closed_for[i] >= swap_after or o["gripper"] < HELD_BELOW
                    closed_for[i] = closed_for[i] + 1 if held else 0
                    if done:
                        live.remove(i)
            results += pool.run([lambda env: env.outcome()] * len(group))
    finally:
        pool.close()
    return results


def eval_episode_seeds(task: Task, episodes: int, seed: int = 0) -> list[int]:
    """Episode seeds of one task under evaluation seed `seed` (0-9), never a demo seed (< 10^7);
    the suite is in them, so spatial/0, spatial_val/0 and spatial_ood/0 draw other episodes."""
    if episodes > 1000 or not 0 <= seed <= 9:
        raise ValueError(f"{episodes} episodes, evaluation seed {seed}: at most 1000, seeds 0..9")
    first = 10_000_000 + 1_000_000 * seed + 1000 * (100 * SUITES.index(task.suite) + task.index)
    return [first + i for i in range(episodes)]


def chance_level(suite: str) -> float:
    """Success of a competent policy that picks a random object (pair) and receptacle."""
    task = TASKS[suite][0]
    n_obj = sum(it.kind == "object" for it in SCENES[task.scene])
    n_rec = sum(it.kind == "receptacle" for it in SCENES[task.scene])
    return 1.0 / (math.comb(n_obj, len(task.steps)) * n_rec ** len(task.steps))


def evaluate(policy: BatchPolicy, suites=SUITES, episodes: int = 10, seeds=(0,),
             paraphrased: bool = False, log=print) -> dict:
    """Success rates per suite (and per task, with the failures' outcomes), `episodes` per task
    and evaluation seed; in_d / ood are the means over the training and OOD suites.
    paraphrased: every task is told paraphrase(task) instead of its instruction."""
    told = {t.id: paraphrase(t) if paraphrased else t.instruction for t in all_tasks(suites)}
    res = {"episodes_per_seed": episodes, "seeds": list(seeds), "suites": {}, "paraphrased": paraphrased}
    t0, n_done = time.time(), 0
    n_total = sum(len(TASKS[s]) for s in suites) * episodes * len(seeds)
    for suite in suites:
        per_seed, per_task, failures, per_episode, grasped = [], {}, {}, {}, []
        for seed in seeds:
            wins = []
            for task in TASKS[suite]:
                outcomes = rollout(policy, task.id, eval_episode_seeds(task, episodes, seed),
                                   instruction=told[task.id])
                named = [o if k == 0 or o == "success" else f"{o} #{k + 1}" for o, k in outcomes]
                per_episode.setdefault(task.id, []).extend(named)    # "no grasp #2": 2nd object
                for why in named:
                    if why != "success":
                        failures[why] = failures.get(why, 0) + 1
                ok = [o == "success" for o, _ in outcomes]
                grasped += [k > 0 or o not in ("no grasp", "wrong object") for o, k in outcomes]
                per_task.setdefault(task.id, []).extend(ok)
                wins += ok
                n_done += len(ok)
            per_seed.append(float(np.mean(wins)))
        rate = float(np.mean(per_seed))
        res["suites"][suite] = {"success": rate, "per_seed": per_seed, "chance": chance_level(suite),
                                "per_task": {k: float(np.mean(v)) for k, v in per_task.items()},
                                "failures": failures, "outcomes": per_episode,
                                "grasped": float(np.mean(grasped))}
        el = time.time() - t0
        why = ", ".join(f"{k} {v}" for k, v in failures.items())
        log(f"  {suite:12s} {100 * rate:5.1f}%  (chance {100 * chance_level(suite):.0f}%, "
            f"grasped the named object {100 * np.mean(grasped):.0f}%)  "
            f"[{n_done}/{n_total} episodes, {el:.0f}s, ETA {el / n_done * (n_total - n_done):.0f}s]"
            + (f"  failures: {why}" if why else ""))
    for key, group in (("in_d", TRAIN_SUITES), ("val", VAL_SUITES), ("ood", OOD_SUITES)):
        rates = [res["suites"][k]["success"] for k in group if k in res["suites"]]
        res[key] = float(np.mean(rates)) if rates else None
    res["avg"] = float(np.mean([v["success"] for v in res["suites"].values()]))
    return res


TABLE_COLUMNS = (("spatial", "Spatial"), ("goal", "Goal"), ("object", "Object"), ("long", "Long"),
                 ("spatial_val", "Spatial-Val"), ("goal_val", "Goal-Val"),
                 ("spatial_ood", "Spatial-OOD"), ("goal_ood", "Goal-OOD"))


def format_table(results: dict[str, dict]) -> str:
    """{row name: evaluate() result} -> the paper's Table 1 layout, success in %."""
    lines = ["| Model | " + " | ".join(c for _, c in TABLE_COLUMNS) + " | AVG |",
             "|" + "---|" * (len(TABLE_COLUMNS) + 2)]
    for name, r in results.items():
        cells = [f"{100 * r['suites'][k]['success']:.1f}" if k in r["suites"] else "-"
                 for k, _ in TABLE_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {100 * r['avg']:.1f} |")
    cells = [f"{100 * chance_level(k):.1f}" for k, _ in TABLE_COLUMNS]
    return "\n".join(lines + ["| chance | " + " | ".join(cells) + " | |"])


# ----------------------------------------------------------------------------------------------
# Pictures and benchmark
# ----------------------------------------------------------------------------------------------
def png_bytes(image: np.ndarray) -> bytes:
    """An (H, W, 3) uint8 image as PNG bytes, with the standard library only."""
    h, w, _ = image.shape
    raw = b"".join(b"\x00" + image[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def render_task(task_id: str, out: str | Path, image_size: int = 128, seed: int = 0) -> None:
    """Third-person and wrist views at the start of an episode and mid-transport, as one PNG."""
    env = TaskEnv(task_id, image_size)
    ep = run_expert(env, seed)
    t = int(np.argmax(ep["phase"] == PHASES.index("transport"))) + 8
    cols = [np.concatenate([ep["third"][i], ep["wrist"][i]], 0) for i in (0, min(t, len(ep["third"]) - 1))]
    Path(out).write_bytes(png_bytes(np.concatenate(cols, 1)))
    env.close()


def env_steps_per_s(task_id: str, image_size: int, n: int = 1000, envs: int = 1,
                    render: bool = True) -> float:
    """Steps/s of random actions, both cameras rendered every step (unless not render); envs > 1
    steps that many envs in lockstep through an EnvPool, as the evaluation harness does."""
    rng = np.random.default_rng(0)
    actions = [np.r_[rng.uniform(-MAX_DPOS, MAX_DPOS, 3), np.zeros(3), rng.choice([-1, 1])]
               for _ in range(n // envs)]
    pool = EnvPool(task_id, envs, image_size)

    def advance(env, a):
        return env.step(a, render) if env.steps < env.max_steps else env.reset(0)

    def all_steps(env):                      # one env: the whole loop in its own thread
        for a in actions:
            advance(env, a)

    try:
        pool.run([lambda env: env.reset(0)] * envs)
        t0 = time.perf_counter()
        if envs == 1:
            pool.run([all_steps])
        else:
            for a in actions:
                pool.run([lambda env: advance(env, a)] * envs)
        return len(actions) * envs / (time.perf_counter() - t0)
    finally:
        pool.close()


def bench(episodes: int = 50, image_size: int = DEFAULT_IMAGE_SIZE, suites=SUITES, compare=False,
          log=print) -> dict:
    """Env steps/s with both cameras (one env, and 10 in an EnvPool), and expert success / time
    per episode. compare: alternate with one env rendered with Mesa's worker threads."""
    task = all_tasks(suites)[0].id
    result = {"image_size": image_size, "tasks": {}}
    for rep in range(3 if compare else 1):
        if compare:
            code = f"import sim_tasks; print(sim_tasks.env_steps_per_s('{task}', {image_size}))"
            env = {**os.environ, "LP_NUM_THREADS": str(os.cpu_count())}   # Mesa's own default
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 env=env, cwd=Path(__file__).parent)
            if out.returncode:
                raise RuntimeError(f"the reference run failed: {out.stderr.strip()[-300:]}")
            result["reference_steps_per_s"] = float(out.stdout.split()[-1])
            log(f"env, Mesa worker threads (reference): {result['reference_steps_per_s']:.0f} steps/s")
        result["env_steps_per_s"] = env_steps_per_s(task, image_size)
        log(f"env, one: {result['env_steps_per_s']:.0f} steps/s")
    physics = 1e3 / env_steps_per_s(task, image_size, render=False)
    log(f"  a step: physics and Python {physics:.2f} ms, both cameras "
        f"{1e3 / result['env_steps_per_s'] - physics:.2f} ms")
    result["pool_steps_per_s"] = env_steps_per_s(task, image_size, envs=10)
    log(f"env, 10 in an EnvPool: {result['pool_steps_per_s']:.0f} steps/s")
    for task in all_tasks(suites):
        env = TaskEnv(task, image_size)
        t0, ok, steps = time.perf_counter(), 0, 0
        for s in range(episodes):
            ep = run_expert(env, 10_000 + s)
            ok += ep["meta"]["success"]
            steps += len(ep["actions"])
        dt = (time.perf_counter() - t0) / episodes
        result["tasks"][task.id] = {"success": ok / episodes, "mean_steps": steps / episodes, "s_per_episode": dt}
        log(f"{task.id:14s} expert success {ok}/{episodes}  {steps / episodes:5.1f} steps  "
            f"{dt * 1000:.0f} ms/episode")
        env.close()
    return result


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim_tasks.py", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("list", help="tasks by suite")
    s.add_argument("--json", action="store_true", help="print the task table as JSON")
    s = sub.add_parser("demos", help="generate scripted expert demos (resumable)")
    s.add_argument("--out", required=True, help="demo folder (index.json + one .npz per episode)")
    s.add_argument("--suites", default="train", help="comma list, or all / train / val / ood")
    s.add_argument("--episodes", type=int, default=20, help="demos per task")
    s.add_argument("--size", type=int, default=DEFAULT_IMAGE_SIZE, help="image size (px)")
    s.add_argument("--seed", type=int, default=0, help="seeds the episodes' layouts and kicks")
    s.add_argument("--action-noise", type=float, default=DEMO_ACTION_NOISE,
                   help="m, DART perturbation of the executed motion (0 = clean demos)")
    s.add_argument("--arrival-kick", type=float, default=DEMO_ARRIVAL_KICK,
                   help="m, half the places are pushed 4 cm .. this far off the receptacle (0 = off)")
    s = sub.add_parser("render", help="save both camera views of a task as PNG")
    s.add_argument("--task", default="goal/0", help="task id, e.g. goal/0 (see list)")
    s.add_argument("--out", default="scene.png", help="PNG path")
    s.add_argument("--size", type=int, default=128, help="image size (px)")
    s.add_argument("--seed", type=int, default=0, help="episode seed (layout jitter)")
    s = sub.add_parser("bench", help="env steps/s and expert success")
    s.add_argument("--episodes", type=int, default=50, help="expert episodes per task")
    s.add_argument("--size", type=int, default=DEFAULT_IMAGE_SIZE, help="image size (px)")
    s.add_argument("--suites", default="all", help="comma list, or all / train / val / ood")
    s.add_argument("--json", help="also write the figures to this JSON file")
    s.add_argument("--compare", action="store_true",
                   help="alternate with a reference run that renders with Mesa's worker threads")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.cmd == "list":
            if args.json:
                print(json.dumps({s: [{"id": t.id, "instruction": t.instruction, "scene": t.scene,
                                       "subtasks": subtask_instructions(t), "max_steps": t.max_steps}
                                      for t in TASKS[s]] for s in SUITES}, indent=1))
            else:
                for s in SUITES:
                    split = "train" if s in TRAIN_SUITES else "val" if s in VAL_SUITES else "test"
                    print(f"{s}  ({split}, scene {TASKS[s][0].scene})")
                    for t in TASKS[s]:
                        print(f"  {t.id:14s} {t.instruction}")
        elif args.cmd == "demos":
            generate_demos(args.out, parse_suites(args.suites), args.episodes, args.size, args.seed,
                           args.action_noise, args.arrival_kick)
            print(f"wrote {args.out}/index.json")
        elif args.cmd == "render":
            render_task(args.task, args.out, args.size, args.seed)
            print(f"wrote {args.out}")
        elif args.cmd == "bench":
            res = bench(args.episodes, args.size, parse_suites(args.suites), args.compare)
            if args.json:
                Path(args.json).write_text(json.dumps(res, indent=1))
    except (ValueError, DemoFileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

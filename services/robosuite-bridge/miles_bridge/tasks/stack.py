"""robosuite's Stack: put the red cube on the green one (two stages: pick, then place)."""

import numpy as np

from . import Grip, Move, Stage, TaskSpec
from ._common import above, square_grasp, yaw_of

CUBE_A_HALF = 0.02
CUBE_B_HALF = 0.025


def demonstrate(scene):
    a = scene.object_pose("cube_a")
    grasp = square_grasp(yaw_of(a.rotation))
    yield Move(above(a.position, grasp, 0.08), gripper="open")
    yield Stage(0)  # the pick's bottleneck: above the red cube
    yield Move(above(a.position, grasp, -0.005), speed=0.08)
    yield Grip("close")
    yield Move(above(a.position, grasp, 0.10), speed=0.1)
    b = scene.object_pose("cube_b").position
    # Where the red cube hangs from the fingers, relative to the tool centre point.
    held = scene.object_pose("cube_a").position - scene.ee_pose().position
    top = b[2] + CUBE_B_HALF + CUBE_A_HALF + 0.006
    yield Move(above(np.array([b[0], b[1], top]) - held, grasp, 0.08), speed=0.12)
    yield Stage(1)  # the place's bottleneck: above the green cube
    yield Move(above(np.array([b[0], b[1], top]) - held, grasp, 0.0), speed=0.05)
    yield Grip("open")
    yield Move(above(np.array([b[0], b[1], top]) - held, grasp, 0.06), speed=0.08)


TASK = TaskSpec(
    name="stack",
    description="put the red cube on the green cube (robosuite Stack)",
    env_name="Stack",
    objects={"cube_a": "cubeA_main", "cube_b": "cubeB_main"},
    handled=["cube_a", "cube_b"],
    demonstrator=demonstrate,
    stages=["pick", "place"],
    step_budget=400,
    position_range_m=0.08,
    yaw_range_rad=3.141592653589793,
)

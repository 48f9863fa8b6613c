"""robosuite's PickPlaceCan: move the can from the left bin into its place in the right bin."""

import numpy as np

from . import Grip, Move, Stage, TaskSpec
from ._common import DOWN, above


def demonstrate(scene):
    can = scene.object_pose("can").position
    yield Move(above(can, DOWN, 0.10), gripper="open")
    yield Stage(0)  # the pick's bottleneck: above the can
    yield Move(above(can, DOWN, 0.02), speed=0.08)
    yield Grip("close")
    yield Move(above(can, DOWN, 0.18), speed=0.1)
    goal = scene.object_pose("can_goal").position
    held = scene.object_pose("can").position - scene.ee_pose().position
    over = np.array([goal[0], goal[1], can[2] + 0.18]) - np.array([held[0], held[1], 0.0])
    yield Move(above(over, DOWN, 0.0), speed=0.12)
    yield Stage(1)  # the place's bottleneck: above the can's quadrant of the right bin
    yield Move(above(over, DOWN, -0.10), speed=0.06)  # release just above the bin floor
    yield Grip("open")
    yield Move(above(over, DOWN, 0.0), speed=0.08)


TASK = TaskSpec(
    name="pick_place_can",
    description="move the can into its quadrant of the right bin (robosuite PickPlaceCan)",
    env_name="PickPlaceCan",
    objects={"can": "Can_main", "can_goal": "VisualCan_main"},
    handled=["can"],
    demonstrator=demonstrate,
    stages=["pick", "place"],
    step_budget=500,
    position_range_m=0.1,
    yaw_range_rad=3.141592653589793,
)

"""robosuite's NutAssemblySquare: pick the square nut up by its handle and drop it over the
square peg."""

import numpy as np
from scipy.spatial.transform import Rotation

from miles_bridge.frames import Pose
from miles_bridge.tasks import Grip, Move, Stage, TaskSpec
from miles_bridge.tasks._common import DOWN, above, yaw_of

# robosuite's square-nut.xml: the handle's centre in the nut's frame.
HANDLE_IN_NUT = np.array([0.054, 0.0, 0.0])
# The peg rises 0.13 m above the table; the nut is carried with its bottom above that.
CARRY_Z = 0.20
# Where the hand lets go: the nut's centre just above the peg's top, so it drops straight on.
RELEASE_Z = 0.145


def handle_grasp(nut_yaw: float) -> Rotation:
    """Top-down, fingers closing across the handle (along the nut's y); of the two such grips
    the one nearer the hand's start."""
    yaw = (nut_yaw + np.pi / 2) % np.pi - np.pi / 2
    return Rotation.from_euler("z", yaw) * DOWN


def square_up(nut_yaw: float) -> float:
    """The smallest turn about the vertical that brings the nut's square hole in line with the
    peg (any quarter turn more does too)."""
    return -((nut_yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def hand_over_peg(held: Pose, nut: Pose, peg: np.ndarray) -> Pose:
    """Where the hand carries the nut so its centre is over the peg with its hole squared to
    it. The peg stands near the Panda's reach, so of the squared turns (the wrist kept within
    135° of its start) the one that brings the handle, and the hand, nearest the robot."""
    best = None
    for k in range(-2, 3):
        turn = Rotation.from_euler("z", square_up(yaw_of(nut.rotation)) + k * np.pi / 2)
        rotation = turn * held.rotation
        if (DOWN.inv() * rotation).magnitude() > np.deg2rad(135):
            continue
        offset = turn.apply(nut.position - held.position)
        hand = np.array([peg[0] - offset[0], peg[1] - offset[1], held.position[2]])
        if best is None or np.linalg.norm(hand[:2]) < np.linalg.norm(best.position[:2]):
            best = Pose(hand, rotation)
    return best


def demonstrate(scene):
    nut = scene.object_pose("nut")
    yaw = yaw_of(nut.rotation)
    handle = nut.position + nut.rotation.apply(HANDLE_IN_NUT)
    grasp = handle_grasp(yaw)
    yield Move(above(handle, grasp, 0.10), gripper="open")
    yield Stage(0)  # above the handle
    yield Move(above(handle, grasp, 0.0), speed=0.06)
    yield Grip("close")
    yield Move(above(handle, grasp, CARRY_Z - handle[2]), speed=0.1)
    # Carry the nut's centre over the peg, its hole squared to the peg.
    over = hand_over_peg(scene.ee_pose(), scene.object_pose("nut"), scene.object_pose("peg").position)
    yield Move(over, speed=0.1)
    yield Move(above(over.position, over.rotation, RELEASE_Z - over.position[2]), speed=0.04)
    yield Grip("open", wait_s=1.0)
    yield Move(above(over.position, over.rotation, 0.05), speed=0.08)


TASK = TaskSpec(
    name="nut_assembly_square",
    description="put the square nut on the square peg (robosuite NutAssemblySquare)",
    env_name="NutAssemblySquare",
    objects={"nut": "SquareNut_main", "peg": "peg1"},
    still=["peg"],
    handled=["nut"],
    demonstrator=demonstrate,
    step_budget=500,
    position_range_m=0.0575,
    yaw_range_rad=3.141592653589793,
)

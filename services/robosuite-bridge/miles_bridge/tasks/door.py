"""robosuite's Door (with its latch): press the lever handle down, then pull the door open.
"""

import numpy as np
from scipy.spatial.transform import Rotation

from miles_bridge.frames import Pose
from miles_bridge.tasks import Grip, Move, Stage, TaskSpec

# robosuite's door_lock.xml: the lever's grasp point in the latch's frame (the bar runs along
# its x from the pivot, 10 cm off the panel), and the hinge in the door panel's frame.
GRASP_IN_LATCH = np.array([0.12, -0.10, 0.0])
HINGE_IN_DOOR = np.array([0.255, 0.0, 0.0])
PRESS_RAD = 1.3  # lever rotation that frees the latch
OPEN_RAD = 0.38  # success is > 0.3 rad


def side_grip(latch: Rotation) -> Rotation:
    """The hand approaching the bar from the robot's side along the latch's y (towards the
    panel), fingers closing vertically across the bar: a top-down hand would hit the panel."""
    z = latch.apply([0.0, 1.0, 0.0])
    x = np.array([0.0, 0.0, 1.0])
    return Rotation.from_matrix(np.column_stack([x, np.cross(z, x), z]))


def demonstrate(scene):
    latch = scene.object_pose("latch")
    grip = side_grip(latch.rotation)
    pivot = latch.position
    axis = latch.rotation.apply([0.0, 1.0, 0.0])
    g = pivot + latch.rotation.apply(GRASP_IN_LATCH)
    # Turn the hand to the side well clear of the lever, then come in front of it. The grip is
    # about a half turn from the hand's start, too close to 180° for one slerp to pick the way
    # round (one way runs the wrist into its limit): tilt to the mirror grip first (a quarter
    # turn), then roll the wrist in two quarter turns the way that keeps it in range.
    clear = g - 0.2 * axis + np.array([0.0, 0.0, 0.05])
    mirror = grip * Rotation.from_euler("z", np.pi)
    yield Move(Pose(clear, mirror), gripper="open")
    yield Move(Pose(clear, mirror * Rotation.from_euler("z", -np.pi / 2)))
    yield Move(Pose(clear, grip))
    yield Move(Pose(g - 0.08 * axis, grip))
    yield Stage(0)  # in front of the lever
    yield Move(Pose(g, grip), speed=0.06)
    yield Grip("close")
    for a in np.linspace(PRESS_RAD / 4, PRESS_RAD, 4):  # press the lever down about its pivot
        turn = Rotation.from_rotvec(a * axis)
        yield Move(Pose(pivot + turn.apply(g - pivot), turn * grip), speed=0.04)
    door = scene.object_pose("door")
    hinge = door.position + door.rotation.apply(HINGE_IN_DOOR)
    held = scene.ee_pose()
    for phi in np.linspace(OPEN_RAD / 6, OPEN_RAD, 6):  # pull it round its hinge
        turn = Rotation.from_euler("z", phi)
        yield Move(Pose(hinge + turn.apply(held.position - hinge), turn * held.rotation), speed=0.05)
    yield Grip("open", wait_s=0.5)


TASK = TaskSpec(
    name="door",
    description="press the lever down and pull the door open (robosuite Door, latched)",
    env_name="Door",
    objects={"door": "Door_door", "latch": "Door_latch", "frame": "Door_frame"},
    still=["frame"],
    demonstrator=demonstrate,
    stages=["open"],
    step_budget=400,
    position_range_m=0.01,
    yaw_range_rad=0.25,
)

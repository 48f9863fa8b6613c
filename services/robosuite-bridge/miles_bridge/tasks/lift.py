"""robosuite's Lift: pick the red cube up off the table."""

from . import Grip, Move, Stage, TaskSpec
from ._common import above, square_grasp, yaw_of


def demonstrate(scene):
    yield Stage(0)
    cube = scene.object_pose("cube")
    grasp = square_grasp(yaw_of(cube.rotation))
    yield Move(above(cube.position, grasp, 0.08), gripper="open")
    yield Move(above(cube.position, grasp, -0.005), speed=0.08)
    yield Grip("close")
    yield Move(above(cube.position, grasp, 0.15), speed=0.1)


TASK = TaskSpec(
    name="lift",
    description="pick the red cube up off the table (robosuite Lift)",
    env_name="Lift",
    objects={"cube": "cube_main"},
    handled=["cube"],
    demonstrator=demonstrate,
    step_budget=200,
    position_range_m=0.03,
    yaw_range_rad=3.141592653589793,
)

"""NutAssemblySquare with a narrowed placement: a labelled variant beside robosuite's default.

robosuite draws the square nut's yaw over the whole turn and its centre over 5 mm × 11.5 cm,
while the pegs stand fixed in the arena. One demonstration's tail, replayed relative to where
the nut was grasped, then carries it past the peg in most scenes (docs/results.md). Here the nut
is drawn within ±NARROW_Y_M of the range's middle and within ±NARROW_YAW_RAD of yaw 0 — the
same environment, demonstrator and success check otherwise. Load it with
`--task-module plugins/nut_assembly_square_narrow.py` (or `miles run --task-module …`).
"""

import dataclasses

import numpy as np
from robosuite.utils.placement_samplers import SequentialCompositeSampler, UniformRandomSampler

from miles_bridge.tasks.nut_assembly_square import TASK as DEFAULT

NARROW_Y_M = 0.01
NARROW_YAW_RAD = np.deg2rad(10.0)
# robosuite's own ranges and table height for NutAssembly (nut_assembly.py, 1.5.2).
X_RANGE = [-0.115, -0.11]
SQUARE_Y_MIDDLE = (0.11 + 0.225) / 2
ROUND_Y_RANGE = [-0.225, -0.11]
TABLE_OFFSET = np.array([0.0, 0.0, 0.82])


def placement() -> SequentialCompositeSampler:
    """robosuite's two nut samplers, the square nut's narrowed (the round nut is not in the
    scene of the square-only task, but robosuite adds it to its sampler by name)."""
    sampler = SequentialCompositeSampler(name="ObjectSampler")
    for name, y_range, rotation in (
        ("SquareNut", [SQUARE_Y_MIDDLE - NARROW_Y_M, SQUARE_Y_MIDDLE + NARROW_Y_M], [-NARROW_YAW_RAD, NARROW_YAW_RAD]),
        ("RoundNut", ROUND_Y_RANGE, None),
    ):
        sampler.append_sampler(
            UniformRandomSampler(
                name=f"{name}Sampler",
                x_range=X_RANGE,
                y_range=y_range,
                rotation=rotation,
                rotation_axis="z",
                ensure_object_boundary_in_range=False,
                ensure_valid_placement=True,
                reference_pos=TABLE_OFFSET,
                z_offset=0.02,
            )
        )
    return sampler


TASK = dataclasses.replace(
    DEFAULT,
    name="nut_assembly_square_narrow",
    description=(
        f"NutAssemblySquare, the nut within ±{NARROW_Y_M * 100:.0f} cm / "
        f"±{np.rad2deg(NARROW_YAW_RAD):.0f}° (narrowed; robosuite's default is 11.5 cm / 360°)"
    ),
    env_kwargs={**DEFAULT.env_kwargs, "placement_initializer": placement()},
    position_range_m=NARROW_Y_M,
    yaw_range_rad=NARROW_YAW_RAD,
)

"""Shared pieces of the built-in demonstrators: the top-down grasp and its yaw."""

import numpy as np
from scipy.spatial.transform import Rotation

from ..frames import Pose

# The grip site pointing straight down, fingers closing along the world's y (robosuite's
# Panda starts close to this).
DOWN = Rotation.from_matrix(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))


def yaw_of(r: Rotation) -> float:
    """Rotation about the world's z of an object's frame (its x axis projected on the table)."""
    x = r.apply([1.0, 0.0, 0.0])
    return float(np.arctan2(x[1], x[0]))


def square_grasp(yaw: float) -> Rotation:
    """Top-down grasp of a square-footprint object with yaw `yaw`: the nearest of its four
    symmetric grasps to DOWN."""
    theta = (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
    return Rotation.from_euler("z", theta) * DOWN


def above(p: np.ndarray, r: Rotation, dz: float) -> Pose:
    return Pose(np.asarray(p, dtype=float) + np.array([0.0, 0.0, dz]), r)

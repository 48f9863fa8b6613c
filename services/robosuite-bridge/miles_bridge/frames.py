"""Poses between the miles.v1 contract and robosuite's MuJoCo world.

The contract's base frame has its origin under the robot's base on the table surface (x forward,
y left, z up; the table top is z = 0), axes parallel to the world's: robosuite mounts its arms
facing +x. Its end-effector frame is the gripper's grip site, whose +z axis is the approach
direction, as the contract defines it. Quaternions are Hamilton (w, x, y, z) on the wire and scipy
(x, y, z, w) inside.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# Servers reject quaternions whose norm differs from 1 by more than this (the contract's rule).
QUATERNION_NORM_TOLERANCE = 1e-3


@dataclass
class Pose:
    """A rigid transform: position (3,) and rotation."""

    position: np.ndarray
    rotation: Rotation

    def compose(self, other: "Pose") -> "Pose":
        """self * other: `other` expressed in self's frame."""
        return Pose(
            self.position + self.rotation.apply(other.position),
            self.rotation * other.rotation,
        )

    def inverse(self) -> "Pose":
        inv = self.rotation.inv()
        return Pose(-inv.apply(self.position), inv)

    def error_to(self, target: "Pose") -> tuple[float, float]:
        """Translation (m) and rotation (rad) from self to target."""
        dp = float(np.linalg.norm(target.position - self.position))
        dr = float((self.rotation.inv() * target.rotation).magnitude())
        return dp, dr


class InvalidPose(ValueError):
    """A pose the contract refuses (NaN, a quaternion that is not unit)."""


def pose_from_wire(position, quaternion, what: str) -> Pose:
    """A contract pose from its wire parts: position (x, y, z), quaternion (w, x, y, z)."""
    p = np.array(position, dtype=float)
    w, x, y, z = (float(v) for v in quaternion)
    if not np.all(np.isfinite(p)) or not np.all(np.isfinite([w, x, y, z])):
        raise InvalidPose(f"{what} has a non-finite value")
    norm = float(np.sqrt(w * w + x * x + y * y + z * z))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise InvalidPose(f"{what}.orientation is not a unit quaternion (norm {norm:.4f})")
    return Pose(p, Rotation.from_quat([x, y, z, w]))


def quaternion_to_wire(r: Rotation) -> tuple[float, float, float, float]:
    """(w, x, y, z), w ≥ 0."""
    x, y, z, w = r.as_quat()
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    return float(w), float(x), float(y), float(z)


@dataclass
class BaseFrame:
    """The contract's base frame within the MuJoCo world: a translation only."""

    origin: np.ndarray

    def from_world(self, position: np.ndarray, rotation: Rotation) -> Pose:
        return Pose(np.asarray(position, dtype=float) - self.origin, rotation)

    def to_world(self, pose: Pose) -> tuple[np.ndarray, Rotation]:
        return pose.position + self.origin, pose.rotation

    def vector_from_world(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v, dtype=float)

//! MILES' action representation: a relative end-effector transform (translation + rotation
//! vector, in the end-effector frame) and a binary gripper command, min-max normalised to
//! [-1, 1] per component for training (the constants travel in the model manifest).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::robot::Gripper;
use crate::se3::Pose;

/// Per-component min and max of the 7 action values (tx, ty, tz, rx, ry, rz, gripper).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionScaling {
    pub min: [f64; 7],
    pub max: [f64; 7],
}

impl ActionScaling {
    /// Maps real values into [-1, 1]; a component whose range is empty maps to 0.
    pub fn normalise(&self, a: &[f64; 7]) -> [f64; 7] {
        std::array::from_fn(|i| {
            let span = self.max[i] - self.min[i];
            if span.abs() < 1e-12 {
                0.0
            } else {
                2.0 * (a[i] - self.min[i]) / span - 1.0
            }
        })
    }

    /// Maps network outputs in [-1, 1] back to real values.
    pub fn denormalise(&self, x: &[f64; 7]) -> [f64; 7] {
        std::array::from_fn(|i| self.min[i] + (x[i] + 1.0) * 0.5 * (self.max[i] - self.min[i]))
    }
}

/// The 7 action values of a relative transform and gripper command (1 = close).
pub fn action_from_pose(delta: &Pose, gripper: Gripper) -> [f64; 7] {
    let t = delta.translation.vector;
    let r = delta.rotation.scaled_axis();
    let g = if gripper == Gripper::Close { 1.0 } else { 0.0 };
    [t.x, t.y, t.z, r.x, r.y, r.z, g]
}

/// A relative transform and a gripper command from 7 action values; the gripper closes when its
/// value is at least `gripper_threshold`.
pub fn pose_from_action(a: &[f64; 7], gripper_threshold: f64) -> (Pose, Gripper) {
    let delta = Isometry3::from_parts(
        Translation3::new(a[0], a[1], a[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(a[3], a[4], a[5])),
    );
    let g = if a[6] >= gripper_threshold {
        Gripper::Close
    } else {
        Gripper::Open
    };
    (delta, g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::se3::{pose_error, pose_from_xyz_rotvec};

    #[test]
    fn normalisation_round_trips_and_hits_the_ends() {
        let s = ActionScaling {
            min: [-0.01, -0.02, -0.01, -0.1, -0.1, -0.1, 0.0],
            max: [0.01, 0.02, 0.03, 0.1, 0.1, 0.1, 1.0],
        };
        let a = [0.005, -0.02, 0.03, 0.0, 0.05, -0.1, 1.0];
        let n = s.normalise(&a);
        assert!((n[1] + 1.0).abs() < 1e-12 && (n[2] - 1.0).abs() < 1e-12);
        let back = s.denormalise(&n);
        for i in 0..7 {
            assert!((back[i] - a[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn action_pose_round_trip() {
        let p = pose_from_xyz_rotvec([0.003, -0.002, 0.001], [0.01, -0.02, 0.03]);
        let a = action_from_pose(&p, Gripper::Close);
        let (q, g) = pose_from_action(&a, 0.5);
        assert_eq!(g, Gripper::Close);
        let e = pose_error(&p, &q);
        assert!(e.translation_m < 1e-12 && e.rotation_rad < 1e-12);
        assert_eq!(
            pose_from_action(&action_from_pose(&p, Gripper::Open), 0.5).1,
            Gripper::Open
        );
    }
}

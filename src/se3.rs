//! Rigid transforms in SE(3), the vocabulary of both methods: MILES actions are relative
//! end-effector transforms, reachability is a pose error under a tolerance, and augmentation
//! starts are poses sampled within a translation/rotation range around a waypoint.

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// A pose (or a relative transform) in metres and unit quaternions.
pub type Pose = Isometry3<f64>;

/// Builds a pose from a position and a rotation vector (axis × angle, radians).
pub fn pose_from_xyz_rotvec(xyz: [f64; 3], rotvec: [f64; 3]) -> Pose {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_scaled_axis(Vector3::from(rotvec)),
    )
}

/// The transform that takes `from` to `to`, expressed in `from`'s frame:
/// `from * relative_pose(from, to) == to`. This is how MILES infers an action from two
/// consecutive end-effector poses.
pub fn relative_pose(from: &Pose, to: &Pose) -> Pose {
    from.inverse() * to
}

/// Applies a relative transform expressed in `pose`'s own (end-effector) frame.
pub fn apply_relative(pose: &Pose, delta: &Pose) -> Pose {
    pose * delta
}

/// How far apart two poses are.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseError {
    /// Euclidean distance between the positions, metres.
    pub translation_m: f64,
    /// Largest per-axis position difference, metres (the official MILES check is per axis).
    pub max_axis_m: f64,
    /// Angle of the relative rotation, radians.
    pub rotation_rad: f64,
}

impl PoseError {
    pub fn translation_mm(&self) -> f64 {
        self.translation_m * 1e3
    }
    pub fn rotation_deg(&self) -> f64 {
        self.rotation_rad.to_degrees()
    }
    /// True when within a per-axis position tolerance and a rotation tolerance.
    pub fn within(&self, per_axis_m: f64, rotation_rad: f64) -> bool {
        self.max_axis_m <= per_axis_m && self.rotation_rad <= rotation_rad
    }
}

/// Error between an achieved and a target pose.
pub fn pose_error(achieved: &Pose, target: &Pose) -> PoseError {
    let d = target.translation.vector - achieved.translation.vector;
    PoseError {
        translation_m: d.norm(),
        max_axis_m: d.amax(),
        rotation_rad: achieved.rotation.angle_to(&target.rotation),
    }
}

/// True when a relative transform moves less than the given amounts (MILES deployment stops the
/// closed-loop policy once it keeps predicting the identity).
pub fn is_identity(delta: &Pose, per_axis_m: f64, rotation_rad: f64) -> bool {
    delta.translation.vector.amax() <= per_axis_m && delta.rotation.angle() <= rotation_rad
}

/// Interpolates between two poses: linear in position, spherical in rotation. `t` in [0, 1].
pub fn interpolate(a: &Pose, b: &Pose, t: f64) -> Pose {
    let p = a.translation.vector.lerp(&b.translation.vector, t);
    let r = a
        .rotation
        .try_slerp(&b.rotation, t, 1e-9)
        .unwrap_or(b.rotation);
    Isometry3::from_parts(Translation3::from(p), r)
}

/// A sampling range around a pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplingRange {
    /// Half-width of the translation cube, per axis, metres.
    pub translation_m: f64,
    /// Largest rotation angle, radians.
    pub rotation_rad: f64,
}

impl Default for SamplingRange {
    /// The MILES paper's collection range: ±4 cm, ±4°.
    fn default() -> Self {
        Self {
            translation_m: 0.04,
            rotation_rad: 4f64.to_radians(),
        }
    }
}

/// Samples a pose around `center`: translation uniform in the cube ±r per axis (base frame),
/// rotation about a uniformly random axis by an angle uniform in [0, r_rot], applied about the
/// centre's own position (so the tool tip does not swing away). This is both MILES' augmentation
/// start distribution and the evaluation protocol's start perturbation.
pub fn sample_pose_within<R: Rng + ?Sized>(
    center: &Pose,
    range: &SamplingRange,
    rng: &mut R,
) -> Pose {
    let r = range.translation_m;
    let dt = if r > 0.0 {
        Vector3::new(
            rng.random_range(-r..=r),
            rng.random_range(-r..=r),
            rng.random_range(-r..=r),
        )
    } else {
        Vector3::zeros()
    };
    let axis = random_unit_vector(rng);
    let angle = if range.rotation_rad > 0.0 {
        rng.random_range(0.0..=range.rotation_rad)
    } else {
        0.0
    };
    let dr = UnitQuaternion::from_axis_angle(&axis, angle);
    Isometry3::from_parts(
        Translation3::from(center.translation.vector + dt),
        dr * center.rotation,
    )
}

/// A direction uniformly distributed on the unit sphere.
pub fn random_unit_vector<R: Rng + ?Sized>(rng: &mut R) -> Unit<Vector3<f64>> {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..=1.0),
            rng.random_range(-1.0..=1.0),
            rng.random_range(-1.0..=1.0),
        );
        let n = v.norm();
        if n > 1e-3 && n <= 1.0 {
            return Unit::new_unchecked(v / n);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn some_pose() -> Pose {
        pose_from_xyz_rotvec([0.5, -0.1, 0.2], [3.0, 0.2, -0.1])
    }

    #[test]
    fn relative_pose_round_trips() {
        let a = some_pose();
        let b = pose_from_xyz_rotvec([0.52, -0.08, 0.15], [2.9, 0.1, 0.3]);
        let d = relative_pose(&a, &b);
        let b2 = apply_relative(&a, &d);
        let e = pose_error(&b2, &b);
        assert!(e.translation_m < 1e-12 && e.rotation_rad < 1e-9, "{e:?}");
    }

    #[test]
    fn relative_pose_is_in_the_end_effector_frame() {
        // A tool pointing down (rotated pi about x): moving +1 cm along its own z goes down in the world.
        let a = pose_from_xyz_rotvec([0.5, 0.0, 0.2], [std::f64::consts::PI, 0.0, 0.0]);
        let delta = pose_from_xyz_rotvec([0.0, 0.0, 0.01], [0.0, 0.0, 0.0]);
        let b = apply_relative(&a, &delta);
        assert!((b.translation.z - 0.19).abs() < 1e-12);
        let back = relative_pose(&a, &b);
        assert!((back.translation.vector - Vector3::new(0.0, 0.0, 0.01)).norm() < 1e-12);
    }

    #[test]
    fn pose_error_in_mm_and_degrees() {
        let a = pose_from_xyz_rotvec([0.5, 0.0, 0.2], [0.0, 0.0, 0.0]);
        let b = pose_from_xyz_rotvec([0.503, -0.004, 0.2], [0.0, 0.0, 2f64.to_radians()]);
        let e = pose_error(&a, &b);
        assert!((e.translation_mm() - 5.0).abs() < 1e-9);
        assert!((e.max_axis_m - 0.004).abs() < 1e-12);
        assert!((e.rotation_deg() - 2.0).abs() < 1e-9);
        assert!(e.within(0.0041, 2.01f64.to_radians()));
        assert!(!e.within(0.0039, 2.01f64.to_radians()));
        assert!(!e.within(0.0041, 1.99f64.to_radians()));
    }

    #[test]
    fn sampling_stays_within_range_and_covers_it() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let c = some_pose();
        let range = SamplingRange::default();
        let (mut max_axis, mut max_rot) = (0.0f64, 0.0f64);
        for _ in 0..5000 {
            let p = sample_pose_within(&c, &range, &mut rng);
            let d = p.translation.vector - c.translation.vector;
            let rot = c.rotation.angle_to(&p.rotation);
            assert!(d.amax() <= range.translation_m + 1e-12);
            assert!(rot <= range.rotation_rad + 1e-9);
            max_axis = max_axis.max(d.amax());
            max_rot = max_rot.max(rot);
        }
        // The samples reach close to the edges of the range.
        assert!(max_axis > 0.95 * range.translation_m);
        assert!(max_rot > 0.95 * range.rotation_rad);
    }

    #[test]
    fn sampling_is_reproducible_from_a_seed() {
        let c = some_pose();
        let a = sample_pose_within(
            &c,
            &SamplingRange::default(),
            &mut ChaCha8Rng::seed_from_u64(1),
        );
        let b = sample_pose_within(
            &c,
            &SamplingRange::default(),
            &mut ChaCha8Rng::seed_from_u64(1),
        );
        assert_eq!(a, b);
    }

    #[test]
    fn identity_detection() {
        let small = pose_from_xyz_rotvec([0.0005, 0.0, -0.0009], [0.0, 0.001, 0.0]);
        assert!(is_identity(&small, 1e-3, 0.5f64.to_radians()));
        let big = pose_from_xyz_rotvec([0.0015, 0.0, 0.0], [0.0, 0.0, 0.0]);
        assert!(!is_identity(&big, 1e-3, 0.5f64.to_radians()));
    }

    #[test]
    fn interpolation_ends_at_the_endpoints() {
        let a = some_pose();
        let b = pose_from_xyz_rotvec([0.6, 0.1, 0.3], [2.5, 0.5, 0.5]);
        assert!(pose_error(&interpolate(&a, &b, 0.0), &a).rotation_rad < 1e-9);
        assert!(pose_error(&interpolate(&a, &b, 1.0), &b).translation_m < 1e-12);
        let m = interpolate(&a, &b, 0.5);
        let e1 = pose_error(&a, &m).rotation_rad;
        let e2 = pose_error(&m, &b).rotation_rad;
        assert!((e1 - e2).abs() < 1e-9);
    }
}

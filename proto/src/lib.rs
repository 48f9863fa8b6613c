//! # miles-proto
//!
//! The gRPC contract of miles (`proto/miles/v1/*.proto`, package `miles.v1`), compiled with
//! tonic/prost, plus conversions between wire messages and the `miles` library's domain types.
//! Conversions from the wire validate (NaN, non-unit quaternions, missing fields) and return
//! [`miles::ValidationError`]; services map that to `INVALID_ARGUMENT` at their edge.

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("miles.v1");

    /// Encoded `FileDescriptorSet` of the contract, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("miles_v1_descriptor");
}

pub mod client;
pub mod metrics;
pub mod security;
pub mod server;

use miles::interfaces::MotionOutcome;
use miles::robot::{DepthImage, Gripper, Image, ImageEncoding, Observation, RobotState, Wrench};
use miles::se3::Pose;
use miles::validate::{self, ValidationError};
use nalgebra::Vector3;

pub fn vec3_to_pb(v: &Vector3<f64>) -> v1::Vec3 {
    v1::Vec3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

/// A required, finite vector.
pub fn vec3_from_pb(field: &str, v: Option<&v1::Vec3>) -> Result<Vector3<f64>, ValidationError> {
    let v = v.ok_or_else(|| ValidationError::Missing {
        field: field.to_string(),
    })?;
    validate::vector3(field, [v.x, v.y, v.z])
}

pub fn pose_to_pb(p: &Pose) -> v1::Pose {
    let q = p.rotation.quaternion();
    v1::Pose {
        position: Some(vec3_to_pb(&p.translation.vector)),
        orientation: Some(v1::Quaternion {
            w: q.w,
            x: q.i,
            y: q.j,
            z: q.k,
        }),
    }
}

/// A required pose: finite position, unit quaternion.
pub fn pose_from_pb(field: &str, p: Option<&v1::Pose>) -> Result<Pose, ValidationError> {
    let p = p.ok_or_else(|| ValidationError::Missing {
        field: field.to_string(),
    })?;
    let t = p
        .position
        .as_ref()
        .ok_or_else(|| ValidationError::Missing {
            field: format!("{field}.position"),
        })?;
    let q = p
        .orientation
        .as_ref()
        .ok_or_else(|| ValidationError::Missing {
            field: format!("{field}.orientation"),
        })?;
    validate::pose(field, [t.x, t.y, t.z], [q.w, q.x, q.y, q.z])
}

pub fn gripper_to_pb(g: Gripper) -> v1::GripperCommand {
    match g {
        Gripper::Open => v1::GripperCommand::Open,
        Gripper::Close => v1::GripperCommand::Close,
    }
}

/// `None` for UNSPECIFIED ("keep the current command"); an error for unknown enum values.
pub fn gripper_from_pb(field: &str, raw: i32) -> Result<Option<Gripper>, ValidationError> {
    match v1::GripperCommand::try_from(raw) {
        Ok(v1::GripperCommand::Unspecified) => Ok(None),
        Ok(v1::GripperCommand::Open) => Ok(Some(Gripper::Open)),
        Ok(v1::GripperCommand::Close) => Ok(Some(Gripper::Close)),
        Err(_) => Err(ValidationError::Other(format!(
            "{field} = {raw} is not a GripperCommand (0 unspecified, 1 open, 2 close)"
        ))),
    }
}

pub fn motion_outcome_to_pb(o: MotionOutcome) -> v1::MotionOutcome {
    match o {
        MotionOutcome::Settled => v1::MotionOutcome::Settled,
        MotionOutcome::Stalled => v1::MotionOutcome::Stalled,
        MotionOutcome::Timeout => v1::MotionOutcome::Timeout,
        MotionOutcome::ForceLimit => v1::MotionOutcome::ForceLimit,
        MotionOutcome::WorkspaceLimit => v1::MotionOutcome::WorkspaceLimit,
        MotionOutcome::Stopped => v1::MotionOutcome::Stopped,
        MotionOutcome::PeriodElapsed => v1::MotionOutcome::PeriodElapsed,
    }
}

pub fn motion_outcome_from_pb(field: &str, raw: i32) -> Result<MotionOutcome, ValidationError> {
    Ok(match v1::MotionOutcome::try_from(raw) {
        Ok(v1::MotionOutcome::Settled) => MotionOutcome::Settled,
        Ok(v1::MotionOutcome::Stalled) => MotionOutcome::Stalled,
        Ok(v1::MotionOutcome::Timeout) => MotionOutcome::Timeout,
        Ok(v1::MotionOutcome::ForceLimit) => MotionOutcome::ForceLimit,
        Ok(v1::MotionOutcome::WorkspaceLimit) => MotionOutcome::WorkspaceLimit,
        Ok(v1::MotionOutcome::Stopped) => MotionOutcome::Stopped,
        Ok(v1::MotionOutcome::PeriodElapsed) => MotionOutcome::PeriodElapsed,
        Ok(v1::MotionOutcome::Unspecified) | Err(_) => {
            return Err(ValidationError::Other(format!(
                "{field} = {raw} is not a motion outcome"
            )));
        }
    })
}

pub fn wrench_to_pb(w: &Wrench) -> v1::Wrench {
    v1::Wrench {
        force: Some(vec3_to_pb(&w.force)),
        torque: Some(vec3_to_pb(&w.torque)),
    }
}

pub fn wrench_from_pb(w: Option<&v1::Wrench>) -> Wrench {
    let v = |x: Option<&v1::Vec3>| x.map(|v| Vector3::new(v.x, v.y, v.z)).unwrap_or_default();
    Wrench {
        force: v(w.and_then(|w| w.force.as_ref())),
        torque: v(w.and_then(|w| w.torque.as_ref())),
    }
}

pub fn state_to_pb(s: &RobotState) -> v1::RobotState {
    v1::RobotState {
        ee_pose: Some(pose_to_pb(&s.ee_pose)),
        linear_velocity: Some(vec3_to_pb(&s.linear_velocity)),
        angular_velocity: Some(vec3_to_pb(&s.angular_velocity)),
        gripper_width: s.gripper_width,
        gripper_command: gripper_to_pb(s.gripper) as i32,
        wrench: Some(wrench_to_pb(&s.wrench)),
        time_s: s.time_s,
        safety_stop: s.safety_stop,
    }
}

/// A robot state from a server's reply (clients trust their robot, but still check it).
pub fn state_from_pb(s: &v1::RobotState) -> Result<RobotState, ValidationError> {
    Ok(RobotState {
        ee_pose: pose_from_pb("state.ee_pose", s.ee_pose.as_ref())?,
        linear_velocity: vec3_from_pb("state.linear_velocity", s.linear_velocity.as_ref())
            .unwrap_or_default(),
        angular_velocity: vec3_from_pb("state.angular_velocity", s.angular_velocity.as_ref())
            .unwrap_or_default(),
        gripper_width: s.gripper_width,
        gripper: gripper_from_pb("state.gripper_command", s.gripper_command)?
            .unwrap_or(Gripper::Open),
        wrench: wrench_from_pb(s.wrench.as_ref()),
        time_s: s.time_s,
        safety_stop: s.safety_stop,
    })
}

pub fn encoding_to_pb(e: ImageEncoding) -> v1::ImageEncoding {
    match e {
        ImageEncoding::Rgb8 => v1::ImageEncoding::Rgb8,
        ImageEncoding::Png => v1::ImageEncoding::Png,
    }
}

/// UNSPECIFIED means RGB8.
pub fn encoding_from_pb(field: &str, raw: i32) -> Result<ImageEncoding, ValidationError> {
    match v1::ImageEncoding::try_from(raw) {
        Ok(v1::ImageEncoding::Unspecified | v1::ImageEncoding::Rgb8) => Ok(ImageEncoding::Rgb8),
        Ok(v1::ImageEncoding::Png) => Ok(ImageEncoding::Png),
        Err(_) => Err(ValidationError::Other(format!(
            "{field} = {raw} is not an ImageEncoding (1 RGB8, 2 PNG)"
        ))),
    }
}

pub fn image_to_pb(i: &Image) -> v1::Image {
    v1::Image {
        width: i.width,
        height: i.height,
        encoding: encoding_to_pb(i.encoding) as i32,
        data: i.data.clone(),
    }
}

pub fn image_from_pb(i: &v1::Image) -> Result<Image, ValidationError> {
    let encoding = encoding_from_pb("image.encoding", i.encoding)?;
    // In u128: no header, however hostile, overflows it.
    let expected = u128::from(i.width) * u128::from(i.height) * 3;
    if encoding == ImageEncoding::Rgb8 && i.data.len() as u128 != expected {
        return Err(ValidationError::Other(format!(
            "RGB8 image of {}x{} must carry {expected} bytes, got {}",
            i.width,
            i.height,
            i.data.len()
        )));
    }
    Ok(Image {
        width: i.width,
        height: i.height,
        encoding,
        data: i.data.clone(),
    })
}

pub fn observation_to_pb(o: &Observation) -> v1::Observation {
    v1::Observation {
        state: Some(state_to_pb(&o.state)),
        wrist_rgb: Some(image_to_pb(&o.wrist_rgb)),
        wrist_depth: None,
    }
}

/// Depth in millimetres on the wire (0.065 m ≤ range ≤ 65.5 m, 1 mm steps; 0 = no return).
pub fn depth_to_pb(d: &DepthImage) -> v1::DepthImage {
    let data = d.millimetres().flat_map(u16::to_le_bytes).collect();
    v1::DepthImage {
        width: d.width,
        height: d.height,
        data,
    }
}

pub fn depth_from_pb(d: &v1::DepthImage) -> Result<DepthImage, ValidationError> {
    let expected = u128::from(d.width) * u128::from(d.height) * 2;
    if d.data.len() as u128 != expected {
        return Err(ValidationError::Other(format!(
            "depth image of {}x{} must carry {expected} bytes, got {}",
            d.width,
            d.height,
            d.data.len()
        )));
    }
    Ok(DepthImage::from_millimetres(
        d.width,
        d.height,
        d.data
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]])),
    ))
}

pub fn observation_from_pb(o: &v1::Observation) -> Result<Observation, ValidationError> {
    let state = o.state.as_ref().ok_or_else(|| ValidationError::Missing {
        field: "observation.state".into(),
    })?;
    let img = o
        .wrist_rgb
        .as_ref()
        .ok_or_else(|| ValidationError::Missing {
            field: "observation.wrist_rgb".into(),
        })?;
    Ok(Observation {
        state: state_from_pb(state)?,
        wrist_rgb: image_from_pb(img)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use miles::se3::pose_from_xyz_rotvec;
    use proptest::prelude::*;
    use prost::Message;

    proptest! {
        /// Whatever bytes arrive, decoding and converting them answers Ok or an error naming
        /// the field (INVALID_ARGUMENT at the servers): never a panic.
        #[test]
        fn any_bytes_convert_or_fail_without_panic(
            bytes in proptest::collection::vec(any::<u8>(), 0..256)
        ) {
            if let Ok(o) = v1::Observation::decode(bytes.as_slice()) {
                let _ = observation_from_pb(&o);
            }
            if let Ok(r) = v1::MoveToRequest::decode(bytes.as_slice()) {
                let _ = pose_from_pb("target", r.target.as_ref());
                let _ = gripper_from_pb("gripper", r.gripper);
            }
            if let Ok(r) = v1::ApplyActionRequest::decode(bytes.as_slice()) {
                let _ = pose_from_pb("delta", r.delta.as_ref());
            }
            if let Ok(i) = v1::Image::decode(bytes.as_slice()) {
                let _ = image_from_pb(&i);
            }
        }

        /// A pose is accepted exactly when its numbers are finite and its quaternion can be
        /// normalised, and then it is a proper rigid transform.
        #[test]
        fn poses_are_accepted_only_when_usable(
            t in proptest::array::uniform3(prop_oneof![any::<f64>(), -10.0..10.0f64]),
            q in proptest::array::uniform4(prop_oneof![any::<f64>(), -1.0..1.0f64]),
        ) {
            let pb = v1::Pose {
                position: Some(v1::Vec3 { x: t[0], y: t[1], z: t[2] }),
                orientation: Some(v1::Quaternion { w: q[0], x: q[1], y: q[2], z: q[3] }),
            };
            let finite = t.iter().chain(&q).all(|v| v.is_finite());
            match pose_from_pb("p", Some(&pb)) {
                Ok(p) => {
                    prop_assert!(finite);
                    prop_assert!((p.rotation.quaternion().norm() - 1.0).abs() < 1e-9);
                    prop_assert!(p.translation.vector.iter().all(|v| v.is_finite()));
                }
                Err(e) => prop_assert!(e.to_string().starts_with('p'), "{e}"),
            }
        }

        /// Images: an RGB8 header and its byte count must agree, whatever the numbers.
        #[test]
        fn rgb8_sizes_must_match(w in any::<u32>(), h in any::<u32>(), n in 0usize..64) {
            let i = v1::Image { width: w, height: h, encoding: 1, data: vec![0; n] };
            let ok = image_from_pb(&i).is_ok();
            prop_assert_eq!(ok, u128::from(w) * u128::from(h) * 3 == n as u128);
        }
    }

    #[test]
    fn pose_round_trip() {
        let p = pose_from_xyz_rotvec([0.4, -0.2, 0.1], [3.0, 0.1, 0.2]);
        let back = pose_from_pb("p", Some(&pose_to_pb(&p))).unwrap();
        assert!((back.translation.vector - p.translation.vector).norm() < 1e-15);
        assert!(back.rotation.angle_to(&p.rotation) < 1e-12);
    }

    #[test]
    fn missing_orientation_is_named() {
        let p = v1::Pose {
            position: Some(v1::Vec3::default()),
            orientation: None,
        };
        let e = pose_from_pb("target", Some(&p)).unwrap_err();
        assert_eq!(e.to_string(), "target.orientation is missing");
    }

    #[test]
    fn unknown_enum_values_are_rejected() {
        assert!(gripper_from_pb("g", 7).is_err());
        assert!(encoding_from_pb("e", 9).is_err());
        assert_eq!(gripper_from_pb("g", 0).unwrap(), None);
    }
}

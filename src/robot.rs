//! What a robot reports and accepts, independent of any transport: the same types describe the
//! simulator and a physical arm.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::se3::Pose;

/// The binary gripper command of MILES' policy output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Gripper {
    Open,
    Close,
}

/// External force (N) and torque (Nm) on the end effector, in the end-effector frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Wrench {
    pub force: Vector3<f64>,
    pub torque: Vector3<f64>,
}

impl Wrench {
    pub fn force_norm(&self) -> f64 {
        self.force.norm()
    }
    pub fn torque_norm(&self) -> f64 {
        self.torque.norm()
    }
    /// The 6-vector (fx, fy, fz, tx, ty, tz) a policy consumes.
    pub fn to_array(&self) -> [f64; 6] {
        [
            self.force.x,
            self.force.y,
            self.force.z,
            self.torque.x,
            self.torque.y,
            self.torque.z,
        ]
    }
}

/// Proprioception, gripper and wrist force-torque at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    pub ee_pose: Pose,
    pub linear_velocity: Vector3<f64>,
    pub angular_velocity: Vector3<f64>,
    pub gripper_width: f64,
    pub gripper: Gripper,
    pub wrench: Wrench,
    pub time_s: f64,
    pub safety_stop: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ImageEncoding {
    /// Row-major RGB, 3 bytes per pixel.
    Rgb8,
    Png,
}

/// An image as it travels: raw RGB8 or PNG bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub encoding: ImageEncoding,
    pub data: Vec<u8>,
}

/// A wrist depth image: metres along the optical axis per pixel, row-major, 0 = no return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub metres: Vec<f32>,
}

impl DepthImage {
    /// The pixels as whole millimetres, the usual RGB-D wire and file unit (0 = no return,
    /// 65.535 m at most).
    pub fn millimetres(&self) -> impl Iterator<Item = u16> + '_ {
        self.metres
            .iter()
            .map(|&m| (m * 1000.0).round().clamp(0.0, 65535.0) as u16)
    }

    /// The inverse of [`DepthImage::millimetres`].
    pub fn from_millimetres(width: u32, height: u32, mm: impl Iterator<Item = u16>) -> Self {
        Self {
            width,
            height,
            metres: mm.map(|v| f32::from(v) / 1000.0).collect(),
        }
    }
}

/// One synchronised sample of every sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub state: RobotState,
    pub wrist_rgb: Image,
}

/// An axis-aligned box the tool centre point must stay in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Workspace {
    pub min: Vector3<f64>,
    pub max: Vector3<f64>,
}

impl Workspace {
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }
}

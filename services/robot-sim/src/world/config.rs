//! The simulated arm's gains, limits and geometry.

use miles::robot::Workspace;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Gains, limits and geometry of the simulated arm.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RobotConfig {
    pub workspace: Workspace,
    /// Translational stiffness (N/m) and damping ratio of the impedance controller.
    pub kp_linear: f64,
    pub kp_angular: f64,
    pub damping_ratio: f64,
    /// Saturation of the controller's force (N) and torque (Nm).
    pub max_controller_force: f64,
    pub max_controller_torque: f64,
    /// Safety limits on the measured external wrench.
    pub max_force_n: f64,
    pub max_torque_nm: f64,
    pub control_period_s: f64,
    pub max_action_translation_m: f64,
    pub max_action_rotation_rad: f64,
    pub gripper_max_width: f64,
    pub gripper_speed: f64,
    pub hand_mass: f64,
    pub hand_inertia: f64,
    pub camera_fov_rad: f64,
    pub position_tolerance_m: f64,
    pub rotation_tolerance_rad: f64,
    pub default_linear_speed: f64,
    pub default_angular_speed: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            workspace: Workspace {
                min: Vector3::new(0.15, -0.45, 0.0),
                max: Vector3::new(0.85, 0.45, 0.6),
            },
            kp_linear: 2000.0,
            kp_angular: 20.0,
            damping_ratio: 1.0,
            max_controller_force: 35.0,
            max_controller_torque: 4.0,
            max_force_n: 50.0,
            max_torque_nm: 20.0,
            control_period_s: 0.1,
            max_action_translation_m: 0.05,
            max_action_rotation_rad: 15f64.to_radians(),
            gripper_max_width: 0.08,
            gripper_speed: 0.1,
            hand_mass: 1.5,
            hand_inertia: 0.012,
            camera_fov_rad: 70f64.to_radians(),
            position_tolerance_m: 0.001,
            rotation_tolerance_rad: 0.5f64.to_radians(),
            default_linear_speed: 0.15,
            default_angular_speed: 1.0,
        }
    }
}

impl RobotConfig {
    /// Checks a configuration loaded from a file: positive gains, limits and speeds, a
    /// non-empty workspace.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("kp_linear", self.kp_linear),
            ("kp_angular", self.kp_angular),
            ("damping_ratio", self.damping_ratio),
            ("max_controller_force", self.max_controller_force),
            ("max_controller_torque", self.max_controller_torque),
            ("max_force_n", self.max_force_n),
            ("max_torque_nm", self.max_torque_nm),
            ("control_period_s", self.control_period_s),
            ("max_action_translation_m", self.max_action_translation_m),
            ("max_action_rotation_rad", self.max_action_rotation_rad),
            ("gripper_max_width", self.gripper_max_width),
            ("gripper_speed", self.gripper_speed),
            ("hand_mass", self.hand_mass),
            ("hand_inertia", self.hand_inertia),
            ("camera_fov_rad", self.camera_fov_rad),
            ("position_tolerance_m", self.position_tolerance_m),
            ("rotation_tolerance_rad", self.rotation_tolerance_rad),
            ("default_linear_speed", self.default_linear_speed),
            ("default_angular_speed", self.default_angular_speed),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!(
                    "robot config: {name} must be a positive number, got {v}"
                ));
            }
        }
        let (lo, hi) = (self.workspace.min, self.workspace.max);
        if (0..3).any(|i| !(lo[i].is_finite() && hi[i].is_finite() && lo[i] < hi[i])) {
            return Err(format!(
                "robot config: workspace min {lo:?} must be below max {hi:?}"
            ));
        }
        Ok(())
    }
}

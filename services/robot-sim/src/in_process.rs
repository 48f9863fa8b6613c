//! The simulated arm in-process as the library's [`Robot`]: what the gRPC server does for a
//! `Capture` and a `MoveTo`, without the network — for benchmarks that run the library's
//! algorithms against the simulator and judge them by its ground truth.

use miles::interfaces::{InterfaceError, MoveResult, Robot};
use miles::miles::{RgbdCamera, RgbdLook};
use miles::robot::{DepthImage, Gripper, ImageEncoding, Observation};
use miles::se3::Pose;

use crate::episode::Episode;
use crate::motion::{self, Motion, MoveSpec};

/// One reset episode, driven directly; the wrist camera renders RGB8 at `image_size`².
pub struct InProcessArm {
    pub episode: Episode,
    pub image_size: u32,
}

impl Robot for InProcessArm {
    async fn observe(&mut self) -> Result<Observation, InterfaceError> {
        Ok(self.episode.capture(self.image_size, ImageEncoding::Rgb8))
    }
    async fn move_to(
        &mut self,
        target: Pose,
        gripper: Gripper,
        speed: f64,
    ) -> Result<MoveResult, InterfaceError> {
        let w = &mut self.episode.world;
        let spec = MoveSpec::new(w, target).speed(speed).gripper(gripper);
        let m = Motion::move_to(w, &spec);
        let r = motion::run_to_end(w, m);
        Ok(MoveResult {
            outcome: r.outcome,
            pose: w.tcp_pose(),
            peak_force_n: r.peak_force_n,
        })
    }
    /// Not offered in-process: the benchmarks move by `move_to` only.
    async fn apply_action(
        &mut self,
        _: Pose,
        _: Gripper,
        _: f64,
    ) -> Result<(MoveResult, Observation), InterfaceError> {
        Err(InterfaceError::Rejected(
            "apply_action is not offered in-process".into(),
        ))
    }
}

impl RgbdCamera for InProcessArm {
    async fn look(&mut self) -> Result<RgbdLook, InterfaceError> {
        let ep = &self.episode;
        let o = ep.capture(self.image_size, ImageEncoding::Rgb8);
        Ok(RgbdLook {
            camera: o.state.ee_pose * crate::world::camera_in_ee(),
            rgb: o.wrist_rgb,
            depth: DepthImage {
                width: self.image_size,
                height: self.image_size,
                metres: ep.capture_depth(self.image_size),
            },
            fov_y: ep.world.config.camera_fov_rad,
        })
    }
}

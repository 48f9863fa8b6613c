//! Fine alignment by the wrist image: the last few millimetres before a replayed interaction.
//!
//! Beyond the seeds. Self-Replay's reaching network ends its reach 5–15 mm from a bottleneck
//! in scenes it has not seen, and stacking tolerates about 12 mm in all; DOME (Valassakis,
//! Di Palo & Johns, 2022) closes that gap for one-shot imitation by servoing the wrist image
//! onto the demonstration's image at the bottleneck. This module does that with nothing a real
//! arm lacks: the reference image from the demonstration, the live wrist image and small
//! known moves of the hand (uncalibrated visual servoing — the image Jacobian is measured, no
//! camera intrinsics needed).
//!
//! - [`register`] (in [`crate::vision::registration`]): the image-plane similarity (shift,
//!   turn) that carries the reference onto the live image, by colour zero-mean normalised
//!   cross-correlation over a pyramid.
//! - [`static_mask`]: pixels that do not move when the hand does (fingers, a held object):
//!   they would anchor the registration at zero and are left out.
//! - [`ImageJacobian`]: image shift per hand motion (x, y, yaw in the tool frame), from the
//!   calibration moves; [`ImageJacobian::correction`] inverts it.
//! - [`align_to_reference`]: the servo loop over a [`Robot`].

use nalgebra::{Matrix3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::interfaces::{InterfaceError, MotionOutcome, Robot};
use crate::robot::Gripper;
use crate::se3::Pose;
use crate::vision::VisionError;
use crate::vision::registration::{ImageShift, RegisterConfig, ServoImage, register, static_mask};

#[derive(Debug, Error)]
pub enum ServoError {
    #[error(transparent)]
    Image(#[from] VisionError),
    #[error("robot: {0}")]
    Robot(#[from] InterfaceError),
}

/// Image shift (u px, v px, theta rad) per hand motion (x m, y m, yaw rad in the tool frame),
/// measured from the calibration moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageJacobian(pub Matrix3<f64>);

impl ImageJacobian {
    /// From the shifts seen after moving `step_m` along tool x, `step_m` along tool y and
    /// `step_rad` about tool z (each from the same start). `None` if they do not span the
    /// three motions (a flat view, or the image did not follow).
    pub fn from_moves(
        shifts: [ImageShift; 3],
        step_m: f64,
        step_rad: f64,
    ) -> Option<ImageJacobian> {
        let j = Matrix3::from_columns(&[
            shifts[0].as_vector() / step_m,
            shifts[1].as_vector() / step_m,
            shifts[2].as_vector() / step_rad,
        ]);
        // Each motion must move the image: a column of under a pixel per centimetre is noise.
        let columns_ok = (0..2).all(|c| j.column(c).fixed_rows::<2>(0).norm() * 0.01 > 1.0);
        (columns_ok && j.try_inverse().is_some()).then_some(Self(j))
    }

    /// The tool-frame motion that cancels a shift: the hand moves so that the live image
    /// slides back onto the reference.
    pub fn correction(&self, shift: &ImageShift) -> Option<Pose> {
        let q = self.0.try_inverse()? * -shift.as_vector();
        Some(Pose::from_parts(
            Translation3::new(q.x, q.y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q.z),
        ))
    }
}

/// How the servo behaves.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ServoConfig {
    /// Calibration moves: this far along tool x and y, and this turn about tool z.
    pub calibration_step_m: f64,
    pub calibration_step_rad: f64,
    /// At most this many corrections.
    pub iterations: usize,
    /// Done when the next correction would be shorter than this (m) and turn less than
    /// `tolerance_rad`.
    pub tolerance_m: f64,
    pub tolerance_rad: f64,
    /// Also correct the turn about the tool axis. Off by default: the turn is what the image
    /// tells least reliably — on a table the wood grain and the other objects turn with the
    /// room, not with the object — and a grasp of a block or a placement on one needs its
    /// position, not its last degrees (stack_blocks: on, the servo turned the hand 5–12° off).
    pub turn: bool,
    /// The fraction of each computed correction the hand makes.
    pub gain: f64,
    /// The servo never takes the hand further than this from where it started (m).
    pub max_correction_m: f64,
    pub max_correction_rad: f64,
    /// A registration scoring under this is not trusted: the servo stops where it is.
    pub min_score: f64,
    pub speed: f64,
    pub register: RegisterConfig,
}

impl Default for ServoConfig {
    fn default() -> Self {
        Self {
            calibration_step_m: 0.01,
            calibration_step_rad: 4f64.to_radians(),
            iterations: 6,
            tolerance_m: 0.0003,
            tolerance_rad: 0.5f64.to_radians(),
            turn: false,
            gain: 0.9,
            max_correction_m: 0.03,
            max_correction_rad: 15f64.to_radians(),
            min_score: 0.5,
            speed: 0.05,
            register: RegisterConfig::default(),
        }
    }
}

/// Where the image servo starts: the hand's position and its turn about the tool axis, with
/// the height and tilt of the pose the reference image was taken at (a bottleneck). The image
/// can only be matched to the demonstration's from the demonstration's viewpoint: the reach can leave the hand tilted a
/// few degrees (its states were sampled tilted up to 15°), and from a camera 11 cm above the
/// fingers 3° of tilt moves the view by about as much as a centimetre of offset, which the
/// servo would then cancel with a real centimetre. Objects rest on a table, so the
/// bottleneck's tilt and height carry over from the demonstration (as in `height_from_demo`).
pub fn level_to(current: &Pose, bottleneck: &Pose) -> Pose {
    let rel = (bottleneck.rotation.inverse() * current.rotation).to_rotation_matrix();
    let m = rel.matrix();
    let turn = m[(1, 0)].atan2(m[(0, 0)]);
    Pose::from_parts(
        Translation3::new(
            current.translation.x,
            current.translation.y,
            bottleneck.translation.z,
        ),
        bottleneck.rotation * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn),
    )
}

/// What the servo did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ServoOutcome {
    pub corrections: usize,
    /// The shift left at the end (pixels, rad) and its score; `None` if nothing registered.
    pub residual: Option<ImageShift>,
    pub score: Option<f64>,
    /// The hand's motion from where the servo started to where it left it (m, rad).
    pub moved_m: f64,
    pub turned_rad: f64,
    /// Why it stopped early, if it did.
    pub stopped: Option<String>,
}

/// A servo move that ended on a safety limit: the hand touched something (the servo works in
/// free space above the interaction) or left the workspace.
fn hit_something(outcome: MotionOutcome) -> bool {
    matches!(
        outcome,
        MotionOutcome::ForceLimit | MotionOutcome::WorkspaceLimit | MotionOutcome::Stopped
    )
}

async fn look<R: Robot>(robot: &mut R) -> Result<(Pose, ServoImage), ServoError> {
    let o = robot.observe().await?;
    Ok((o.state.ee_pose, ServoImage::from_image(&o.wrist_rgb)?))
}

/// Measures the image Jacobian where the hand is: three small moves (tool x, y, yaw) and back,
/// each image registered against the one taken before. Also returns the mask of pixels that
/// did not move (the fingers, a held object). `None` if the moves were refused or the image
/// did not follow them.
pub async fn calibrate_image_jacobian<R: Robot>(
    robot: &mut R,
    gripper: Gripper,
    cfg: &ServoConfig,
) -> Result<Option<(ImageJacobian, Vec<bool>)>, ServoError> {
    let (here, still) = look(robot).await?;
    let (s, r) = (cfg.calibration_step_m, cfg.calibration_step_rad);
    let moves = [
        Pose::translation(s, 0.0, 0.0),
        Pose::translation(0.0, s, 0.0),
        Pose::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), r),
        ),
    ];
    let mut images = Vec::new();
    for m in moves {
        match robot.move_to(here * m, gripper, cfg.speed).await {
            Ok(r) if !hit_something(r.outcome) => {}
            Ok(_) | Err(InterfaceError::Rejected(_)) => {
                let _ = robot.move_to(here, gripper, cfg.speed).await;
                return Ok(None);
            }
            Err(e) => return Err(e.into()),
        }
        let (_, img) = look(robot).await?;
        images.push(img);
    }
    match robot.move_to(here, gripper, cfg.speed).await {
        Ok(_) | Err(InterfaceError::Rejected(_)) => {}
        Err(e) => return Err(e.into()),
    }
    let mask = static_mask(&still, &images);
    let mut shifts = [ImageShift::default(); 3];
    for (k, img) in images.iter().enumerate() {
        match register(&still, img, Some(&mask), &cfg.register) {
            Some(reg) => shifts[k] = reg.shift,
            None => return Ok(None),
        }
    }
    tracing::debug!(
        ?shifts,
        used = mask.iter().filter(|&&m| m).count(),
        "image Jacobian calibration"
    );
    Ok(ImageJacobian::from_moves(shifts, s, r).map(|j| (j, mask)))
}

/// [`level_to`] the pose `at` where `reference` was taken, then [`align_to_reference`]: the
/// fine alignment as Self-Replay and MILES run it before a replay.
pub async fn level_and_align<R: Robot>(
    robot: &mut R,
    reference: &ServoImage,
    at: &Pose,
    gripper: Gripper,
    cfg: &ServoConfig,
) -> Result<ServoOutcome, ServoError> {
    let (here, _) = look(robot).await?;
    match robot.move_to(level_to(&here, at), gripper, cfg.speed).await {
        Ok(_) | Err(InterfaceError::Rejected(_)) => {}
        Err(e) => return Err(e.into()),
    }
    align_to_reference(robot, reference, gripper, cfg).await
}

/// Servoes the hand until its wrist image matches `reference` (the demonstration's image at
/// the bottleneck): calibrate the image Jacobian here, then register, correct, repeat, within
/// `max_correction_m` of the start. Height and tilt are left as they are.
pub async fn align_to_reference<R: Robot>(
    robot: &mut R,
    reference: &ServoImage,
    gripper: Gripper,
    cfg: &ServoConfig,
) -> Result<ServoOutcome, ServoError> {
    let mut out = ServoOutcome::default();
    let Some((jac, mask)) = calibrate_image_jacobian(robot, gripper, cfg).await? else {
        out.stopped = Some("calibration: the image did not follow the moves".into());
        return Ok(out);
    };
    let (start, _) = look(robot).await?;
    for _ in 0..=cfg.iterations {
        let (here, img) = look(robot).await?;
        out.moved_m = (here.translation.vector - start.translation.vector).norm();
        out.turned_rad = start.rotation.angle_to(&here.rotation);
        let Some(reg) = register(reference, &img, Some(&mask), &cfg.register) else {
            out.stopped = Some("nothing registered".into());
            break;
        };
        out.residual = Some(reg.shift);
        out.score = Some(reg.score);
        if reg.score < cfg.min_score {
            out.stopped = Some(format!("registration score {:.2}", reg.score));
            break;
        }
        let Some(mut full) = jac.correction(&reg.shift) else {
            out.stopped = Some("singular Jacobian".into());
            break;
        };
        if !cfg.turn {
            full.rotation = UnitQuaternion::identity();
        }
        if full.translation.vector.norm() < cfg.tolerance_m
            && full.rotation.angle() < cfg.tolerance_rad
        {
            break;
        }
        if out.corrections == cfg.iterations {
            break;
        }
        let step = Pose::from_parts(
            Translation3::from(full.translation.vector * cfg.gain),
            UnitQuaternion::identity().slerp(&full.rotation, cfg.gain),
        );
        let target = here * step;
        let away = (target.translation.vector - start.translation.vector).norm();
        if away > cfg.max_correction_m
            || start.rotation.angle_to(&target.rotation) > cfg.max_correction_rad
        {
            out.stopped = Some(format!("correction {:.1} mm past the limit", away * 1e3));
            break;
        }
        match robot.move_to(target, gripper, cfg.speed).await {
            Ok(r) if hit_something(r.outcome) => {
                out.stopped = Some(format!("{:?}", r.outcome));
                break;
            }
            Ok(_) => out.corrections += 1,
            Err(InterfaceError::Rejected(m)) => {
                out.stopped = Some(format!("move refused: {m}"));
                break;
            }
            Err(e) => return Err(e.into()),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{Image, ImageEncoding};
    use crate::testing::{KinematicArm, block_on, pose};

    const SIZE: usize = 64;
    /// Ground metres per pixel of the synthetic top-down camera.
    const M_PER_PX: f64 = 0.001;

    /// A table seen from straight above: a smooth background, three coloured squares, and
    /// (optionally) a dark "finger" fixed in the image.
    fn scene_colour(x: f64, y: f64) -> [f64; 3] {
        let squares = [
            ((0.004, 0.002), 0.008, [0.9, 0.15, 0.1]),
            ((-0.014, -0.01), 0.006, [0.1, 0.7, 0.2]),
            ((0.016, -0.015), 0.005, [0.15, 0.2, 0.85]),
        ];
        for ((cx, cy), h, c) in squares {
            if (x - cx).abs() < h && (y - cy).abs() < h {
                return c;
            }
        }
        let g = 0.5 + 0.08 * (90.0 * x).sin() * (70.0 * y).cos();
        [g, g * 0.9, g * 0.7]
    }

    fn render(p: &Pose, finger: bool) -> Image {
        let (sin, cos) = p.rotation.euler_angles().2.sin_cos();
        let mut data = Vec::with_capacity(SIZE * SIZE * 3);
        for py in 0..SIZE {
            for px in 0..SIZE {
                let c = if finger && (4..14).contains(&px) && py > 40 {
                    [0.15, 0.15, 0.15]
                } else {
                    let (cx, cy) = ((px as f64 - 31.5) * M_PER_PX, (py as f64 - 31.5) * M_PER_PX);
                    let (wx, wy) = (
                        p.translation.x + cos * cx - sin * cy,
                        p.translation.y + sin * cx + cos * cy,
                    );
                    scene_colour(wx, wy)
                };
                data.extend(c.map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8));
            }
        }
        Image {
            width: SIZE as u32,
            height: SIZE as u32,
            encoding: ImageEncoding::Rgb8,
            data,
        }
    }

    /// A kinematic arm over that table, its camera looking straight down.
    fn top_down_arm(pose: Pose, finger: bool) -> KinematicArm {
        KinematicArm::at(pose).with_camera(move |p| render(p, finger))
    }

    fn at(x: f64, y: f64, yaw_deg: f64) -> Pose {
        let mut p = pose(x, y, 0.1);
        p.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
        p
    }

    fn img(p: &Pose, finger: bool) -> ServoImage {
        ServoImage::from_image(&render(p, finger)).unwrap()
    }

    #[test]
    fn registration_recovers_a_known_shift_and_turn() {
        let reference = img(&at(0.0, 0.0, 0.0), false);
        // The hand 6 mm along x and 3 mm along −y: the scene slides the opposite way.
        let live = img(&at(0.006, -0.003, 0.0), false);
        let r = register(&reference, &live, None, &RegisterConfig::default()).unwrap();
        assert!((r.shift.u + 6.0).abs() < 0.6, "{r:?}");
        assert!((r.shift.v - 3.0).abs() < 0.6, "{r:?}");
        assert!(r.shift.theta.abs() < 1.5f64.to_radians(), "{r:?}");
        assert!(r.score > 0.9, "{r:?}");
        let turned = img(&at(0.0, 0.0, 5.0), false);
        let r = register(&reference, &turned, None, &RegisterConfig::default()).unwrap();
        assert!(
            (r.shift.theta + 5f64.to_radians()).abs() < 1f64.to_radians(),
            "{r:?}"
        );
        // Images of different sizes do not register.
        let small = ServoImage {
            width: 32,
            height: 32,
            rgb: vec![0.5; 32 * 32 * 3],
        };
        assert!(register(&reference, &small, None, &RegisterConfig::default()).is_none());
    }

    #[test]
    fn the_static_mask_covers_what_moves_with_the_camera() {
        let still = img(&at(0.0, 0.0, 0.0), true);
        let moved = [
            img(&at(0.005, 0.0, 0.0), true),
            img(&at(0.0, 0.005, 0.0), true),
        ];
        let mask = static_mask(&still, &moved);
        // The finger's edges (x = 4 and 13, below row 40) are masked, most of the scene not.
        assert!(!mask[50 * SIZE + 13] && !mask[50 * SIZE + 4]);
        let used = mask.iter().filter(|&&m| m).count();
        assert!(used > SIZE * SIZE * 3 / 4, "{used}");
    }

    #[test]
    fn the_servo_brings_the_hand_onto_the_reference_view() {
        let goal = at(0.0, 0.0, 0.0);
        let reference = img(&goal, true);
        let mut arm = top_down_arm(at(0.007, -0.005, 4.0), true);
        let out = block_on(align_to_reference(
            &mut arm,
            &reference,
            Gripper::Open,
            &ServoConfig::default(),
        ))
        .unwrap();
        let e = arm.pose.translation.vector - goal.translation.vector;
        assert!(e.norm() < 0.001, "{:.2} mm off: {out:?}", e.norm() * 1e3);
        assert!(out.corrections >= 1 && out.stopped.is_none(), "{out:?}");
        assert!((out.moved_m - 0.0086).abs() < 0.0015, "{out:?}");
        // The turn is left alone by default, and corrected when asked.
        assert!(out.turned_rad < 1e-9, "{out:?}");
        let mut arm = top_down_arm(at(0.007, -0.005, 4.0), true);
        let turning = ServoConfig {
            turn: true,
            ..ServoConfig::default()
        };
        let out = block_on(align_to_reference(
            &mut arm,
            &reference,
            Gripper::Open,
            &turning,
        ))
        .unwrap();
        let e = arm.pose.translation.vector - goal.translation.vector;
        assert!(e.norm() < 0.001, "{:.2} mm off: {out:?}", e.norm() * 1e3);
        assert!(
            goal.rotation.angle_to(&arm.pose.rotation) < 1f64.to_radians(),
            "{out:?}"
        );
        // A correction past the limit is not made: the hand stays where the servo found it.
        let mut far = top_down_arm(at(0.007, -0.005, 4.0), true);
        let tight = ServoConfig {
            max_correction_m: 0.002,
            ..ServoConfig::default()
        };
        let out = block_on(align_to_reference(
            &mut far,
            &reference,
            Gripper::Open,
            &tight,
        ))
        .unwrap();
        assert_eq!(out.corrections, 0, "{out:?}");
        assert!(out.stopped.is_some_and(|s| s.contains("limit")));
        assert_eq!(far.pose, at(0.007, -0.005, 4.0));
        // 3 calibration moves and the return.
        assert_eq!(far.moves.len(), 4);
    }
}

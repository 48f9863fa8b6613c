//! Test helpers shared by the library's unit tests and, with the `testing` feature, by other
//! crates' tests: a poll-to-completion executor for the in-memory robots, poses, a fake DINO
//! answer, a plate with a hole, and a synthetic episode.

use std::future::Future;
use std::pin::pin;
use std::task::{Context, Poll, Waker};

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use nalgebra::Vector3;

use crate::interfaces::{InterfaceError, MotionOutcome, MoveResult, Perception, Policy, Robot};
use crate::robot::{DepthImage, Gripper, Image, ImageEncoding, Observation, RobotState, Wrench};
use crate::se3::Pose;
use crate::vision::PatchSimilarity;

/// The in-memory robots and perception of the tests are always ready, so polling completes them.
pub fn block_on<F: Future>(f: F) -> F::Output {
    let mut f = pin!(f);
    let mut cx = Context::from_waker(Waker::noop());
    loop {
        if let Poll::Ready(v) = f.as_mut().poll(&mut cx) {
            return v;
        }
    }
}

/// A pose with the identity rotation.
pub fn pose(x: f64, y: f64, z: f64) -> Pose {
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

/// What a fake "DINO" answers: one patch whose similarity is `mean`, against MILES' θ.
pub fn one_patch_similarity(mean: f64) -> PatchSimilarity {
    PatchSimilarity {
        mean,
        min: mean,
        p05: mean,
        fraction_below: 0.0,
        threshold: 0.94,
        patches: 1,
    }
}

/// An observation of a still arm at `pose` with `gripper`, seeing a 1×1 black wrist image.
pub fn observation(pose: Pose, gripper: Gripper) -> Observation {
    Observation {
        state: RobotState {
            ee_pose: pose,
            linear_velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
            gripper_width: 0.0,
            gripper,
            wrench: Wrench::default(),
            time_s: 0.0,
            safety_stop: false,
        },
        wrist_rgb: Image {
            width: 1,
            height: 1,
            encoding: ImageEncoding::Rgb8,
            data: vec![0; 3],
        },
    }
}

/// What a [`KinematicArm`]'s wrist camera sees from a pose.
pub type Camera = Box<dyn Fn(&Pose) -> Image + Send>;

/// A kinematic arm: reaches every target exactly and logs it — `moves` for `move_to`, `steps`
/// for `apply_action` — and where the gripper was commanded open after being closed (a
/// release). Its camera sees a 1×1 black image unless
/// given one ([`KinematicArm::with_camera`]).
pub struct KinematicArm {
    pub pose: Pose,
    pub gripper: Gripper,
    pub moves: Vec<Pose>,
    pub steps: Vec<Pose>,
    pub releases: Vec<Pose>,
    camera: Option<Camera>,
}

impl KinematicArm {
    /// At `pose` with the gripper open.
    pub fn at(pose: Pose) -> Self {
        Self {
            pose,
            gripper: Gripper::Open,
            moves: vec![],
            steps: vec![],
            releases: vec![],
            camera: None,
        }
    }

    /// With a camera that renders what the arm sees from its pose.
    pub fn with_camera(mut self, camera: impl Fn(&Pose) -> Image + Send + 'static) -> Self {
        self.camera = Some(Box::new(camera));
        self
    }

    pub fn obs(&self) -> Observation {
        let mut o = observation(self.pose, self.gripper);
        if let Some(camera) = &self.camera {
            o.wrist_rgb = camera(&self.pose);
        }
        o
    }

    fn go(&mut self, target: Pose, gripper: Gripper) -> MoveResult {
        if self.gripper == Gripper::Close && gripper == Gripper::Open {
            self.releases.push(target);
        }
        self.pose = target;
        self.gripper = gripper;
        MoveResult {
            outcome: MotionOutcome::Settled,
            pose: target,
            peak_force_n: 0.0,
        }
    }
}

impl Robot for KinematicArm {
    async fn observe(&mut self) -> Result<Observation, InterfaceError> {
        Ok(self.obs())
    }
    async fn move_to(
        &mut self,
        target: Pose,
        gripper: Gripper,
        _speed: f64,
    ) -> Result<MoveResult, InterfaceError> {
        self.moves.push(target);
        Ok(self.go(target, gripper))
    }
    async fn apply_action(
        &mut self,
        delta: Pose,
        gripper: Gripper,
        _duration_s: f64,
    ) -> Result<(MoveResult, Observation), InterfaceError> {
        let target = self.pose * delta;
        self.steps.push(target);
        let r = self.go(target, gripper);
        Ok((r, self.obs()))
    }
}

/// A "DINO" that compares images: the same bytes as the reference → 1.0, anything else → 0.5
/// (a changed scene). Counts its checks.
#[derive(Default)]
pub struct ImageDino {
    pub refs: std::collections::HashMap<String, Image>,
    pub checks: usize,
}

impl Perception for ImageDino {
    async fn set_reference(&mut self, id: &str, image: &Image) -> Result<(), InterfaceError> {
        self.refs.insert(id.into(), image.clone());
        Ok(())
    }
    async fn similarity(
        &mut self,
        id: &str,
        live: &Image,
    ) -> Result<PatchSimilarity, InterfaceError> {
        self.checks += 1;
        let r = self
            .refs
            .get(id)
            .ok_or_else(|| InterfaceError::Rejected(format!("no reference {id}")))?;
        let mean = if r.data == live.data { 1.0 } else { 0.5 };
        Ok(one_patch_similarity(mean))
    }
}

/// A "DINO" over a scene that looks as it did for `undisturbed` checks, then as if knocked.
/// Counts the references it was given and its checks.
pub struct CountingDino {
    pub references: usize,
    pub checks: usize,
    pub undisturbed: usize,
}

impl CountingDino {
    /// A scene nothing ever disturbs.
    pub fn calm() -> Self {
        Self::knocked_after(usize::MAX)
    }
    pub fn knocked_after(undisturbed: usize) -> Self {
        Self {
            references: 0,
            checks: 0,
            undisturbed,
        }
    }
}

impl Perception for CountingDino {
    async fn set_reference(&mut self, _: &str, _: &Image) -> Result<(), InterfaceError> {
        self.references += 1;
        Ok(())
    }
    async fn similarity(&mut self, _: &str, _: &Image) -> Result<PatchSimilarity, InterfaceError> {
        self.checks += 1;
        let mean = if self.checks > self.undisturbed {
            0.5
        } else {
            1.0
        };
        Ok(one_patch_similarity(mean))
    }
}

/// A policy that servoes toward `target` in steps of at most 4 mm (a perfectly learnt MILES
/// policy); with `drift`, it never predicts the identity. Counts its resets.
pub struct ServoingPolicy {
    pub target: Pose,
    pub drift: bool,
    pub resets: usize,
}

impl Policy for ServoingPolicy {
    async fn reset(&mut self) -> Result<(), InterfaceError> {
        self.resets += 1;
        Ok(())
    }
    async fn act(&mut self, o: &Observation) -> Result<(Pose, Gripper), InterfaceError> {
        if self.drift {
            return Ok((pose(0.002, 0.0, 0.0), Gripper::Open));
        }
        let d = o.state.ee_pose.inverse() * self.target;
        let t = d.translation.vector;
        let step = if t.norm() > 0.004 {
            t * (0.004 / t.norm())
        } else {
            t
        };
        Ok((pose(step.x, step.y, step.z), Gripper::Open))
    }
}

/// A plate at z = 0 with a hole at (hx, hy), 0.4 mm of clearance each way, for a tool moving
/// down: the arm stops on the plate unless it is within the clearance.
pub struct Plate {
    pub pose: Pose,
    pub hole: (f64, f64),
    pub moves: usize,
}

impl Robot for Plate {
    async fn observe(&mut self) -> Result<Observation, InterfaceError> {
        Ok(observation(self.pose, Gripper::Close))
    }
    async fn move_to(
        &mut self,
        target: Pose,
        _g: Gripper,
        _s: f64,
    ) -> Result<MoveResult, InterfaceError> {
        self.moves += 1;
        let t = target.translation.vector;
        let inside = (t.x - self.hole.0).abs() < 0.0004 && (t.y - self.hole.1).abs() < 0.0004;
        let z = if inside { t.z } else { t.z.max(0.0) };
        self.pose = pose(t.x, t.y, z);
        Ok(MoveResult {
            outcome: if z == t.z {
                MotionOutcome::Settled
            } else {
                MotionOutcome::Stalled
            },
            pose: self.pose,
            peak_force_n: 0.0,
        })
    }
    async fn apply_action(
        &mut self,
        _: Pose,
        _: Gripper,
        _: f64,
    ) -> Result<(MoveResult, Observation), InterfaceError> {
        Err(InterfaceError::Rejected("not used".into()))
    }
}

/// A synthetic episode: `frames` frames of `size`² RGB with a pattern that differs per frame.
pub fn test_episode(index: u64, frames: usize, size: u32) -> crate::dataset::Episode {
    crate::dataset::Episode {
        index,
        kind: crate::dataset::EpisodeKind::Augmentation,
        task: "t".into(),
        waypoint: Some(3),
        width: size,
        height: size,
        fps: 10.0,
        frames: (0..frames)
            .map(|i| crate::dataset::Frame {
                rgb: (0..size * size * 3)
                    .map(|p| (p as usize * 7 + i * 13) as u8)
                    .collect(),
                wrench: [i as f32, 1.0, -2.0, 0.1, 0.2, 0.3],
                ee_pose: [0.4, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0],
                action: [0.001 * i as f32, 0.0, -0.002, 0.0, 0.01, 0.0, 1.0],
                stage: 1,
                reached: i + 1 == frames,
            })
            .collect(),
    }
}

/// A synthetic RGB-D look from `camera` (looking along its z) over a table at z = 0 with a red
/// L-shaped block and a blue square, both moved by (dx, dy, yaw) about the origin.
pub fn table_view(camera: Pose, size: u32, dx: f64, dy: f64, yaw: f64) -> (Image, DepthImage) {
    let (w, h) = (size as usize, size as usize);
    let fov = 60f64.to_radians();
    let f = (h as f64 / 2.0) / (fov / 2.0).tan();
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    let inv = |p: nalgebra::Vector2<f64>| {
        nalgebra::Rotation2::new(-yaw) * (p - nalgebra::Vector2::new(dx, dy))
    };
    for y in 0..h {
        for x in 0..w {
            let ray = camera.rotation
                * Vector3::new(
                    (x as f64 + 0.5 - w as f64 / 2.0) / f,
                    (y as f64 + 0.5 - h as f64 / 2.0) / f,
                    1.0,
                );
            let o = camera.translation.vector;
            // Intersect the top faces (z = 0.03 for the objects), then the table.
            let mut hit = None;
            for (z, colour) in [(0.03, None), (0.0, Some([200u8, 200, 200]))] {
                let s = (z - o.z) / ray.z;
                if s <= 0.0 {
                    continue;
                }
                let p = o + ray * s;
                let local = inv(p.xy());
                let c = match colour {
                    Some(c) => Some(c),
                    None => {
                        let red = (0.0..0.06).contains(&local.x) && (0.0..0.02).contains(&local.y)
                            || (0.0..0.02).contains(&local.x) && (0.0..0.05).contains(&local.y);
                        let blue =
                            (-0.07..-0.04).contains(&local.x) && (-0.05..-0.02).contains(&local.y);
                        if red {
                            Some([220, 30, 30])
                        } else if blue {
                            Some([30, 30, 220])
                        } else {
                            None
                        }
                    }
                };
                if let Some(c) = c {
                    let cam = camera.inverse() * nalgebra::Point3::from(p);
                    hit = Some((c, cam.z));
                    break;
                }
            }
            if let Some((c, z)) = hit {
                rgb[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
                depth[y * w + x] = z as f32;
            }
        }
    }
    (
        Image {
            width: size,
            height: size,
            encoding: ImageEncoding::Rgb8,
            data: rgb,
        },
        DepthImage {
            width: size,
            height: size,
            metres: depth,
        },
    )
}

/// A [`KinematicArm`] with an RGB-D wrist camera at the hand, looking at [`table_view`]'s
/// scene moved by `scene` = (dx, dy, yaw): what B.1 needs of a robot.
pub struct RgbdKinematicArm {
    pub arm: KinematicArm,
    pub scene: (f64, f64, f64),
    pub size: u32,
}

impl Robot for RgbdKinematicArm {
    async fn observe(&mut self) -> Result<Observation, InterfaceError> {
        self.arm.observe().await
    }
    async fn move_to(
        &mut self,
        target: Pose,
        gripper: Gripper,
        speed: f64,
    ) -> Result<MoveResult, InterfaceError> {
        self.arm.move_to(target, gripper, speed).await
    }
    async fn apply_action(
        &mut self,
        delta: Pose,
        gripper: Gripper,
        duration_s: f64,
    ) -> Result<(MoveResult, Observation), InterfaceError> {
        self.arm.apply_action(delta, gripper, duration_s).await
    }
}

impl crate::miles::RgbdCamera for RgbdKinematicArm {
    async fn look(&mut self) -> Result<crate::miles::RgbdLook, InterfaceError> {
        let (dx, dy, yaw) = self.scene;
        let (rgb, depth) = table_view(self.arm.pose, self.size, dx, dy, yaw);
        Ok(crate::miles::RgbdLook {
            rgb,
            depth,
            camera: self.arm.pose,
            fov_y: 60f64.to_radians(),
        })
    }
}

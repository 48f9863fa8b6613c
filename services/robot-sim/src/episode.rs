//! An episode: a task's scene built from a seed with its variation, the robot in it, and the
//! ground truth that only the simulator knows.

use std::cell::RefCell;

use miles::robot::{Gripper, Image, ImageEncoding, Observation};
use miles::se3::Pose;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera;
use crate::tasks::{Evaluation, Task, TaskScene, add_distractors, add_distractors_in_view};
use crate::world::{Lighting, Placement, RobotConfig, Role, SceneBuilder, SimWorld};

/// Appearance and sensor variation of an episode (the evaluation protocol's variations).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Variation {
    /// 0 = nominal light; 1 = full jitter of direction (±25°) and intensity (±30%).
    pub lighting: f64,
    /// Per-pixel Gaussian noise, 8-bit units.
    pub camera_noise: f64,
    pub distractors: u32,
    pub shadows: bool,
    pub wrench_noise: f64,
    /// Object placement range; `None` = the task's own.
    pub placement: Option<Placement>,
    /// How far the in-hand pose of a tool the task starts holding varies.
    pub grasp: GraspRange,
    /// Distractors near the task's objects, where the wrist camera sees them.
    pub distractors_in_view: bool,
}

impl Variation {
    /// Evaluation protocol version 2's scene: objects within ±8 cm / ±30°, the starting grasp
    /// within ±1.5 mm / ±3°, three distractors in view (the orchestrator's default evaluation).
    pub fn protocol_v2() -> Self {
        Self {
            placement: Some(Placement {
                position_m: 0.08,
                yaw_rad: 30f64.to_radians(),
            }),
            grasp: GraspRange {
                offset_m: 0.0015,
                yaw_rad: 3f64.to_radians(),
            },
            distractors: 3,
            distractors_in_view: true,
            ..Self::default()
        }
    }
}

/// Half-ranges of a starting grasp's in-hand pose: an offset along the fingers' pads (the
/// hand's x, metres) and a rotation about the tool's axis (the hand's z, radians). Zero = the
/// task's fixed grasp.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GraspRange {
    pub offset_m: f64,
    pub yaw_rad: f64,
}

impl GraspRange {
    /// The in-hand pose of the tool relative to the task's nominal grasp, drawn from the
    /// episode's seed (its own stream, so that the scene's other draws stay as they were).
    pub fn draw(&self, seed: u64) -> Pose {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0067_7261_7370);
        let dx = rng.random_range(-1.0..=1.0) * self.offset_m;
        let yaw = rng.random_range(-1.0..=1.0) * self.yaw_rad;
        Isometry3::from_parts(
            Translation3::new(dx, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
        )
    }
}

/// Ground truth about one object.
#[derive(Debug, Clone)]
pub struct ObjectTruth {
    pub name: String,
    pub pose: Pose,
    pub moved_m: f64,
    pub rotated_rad: f64,
}

#[derive(Debug, Clone)]
pub struct GroundTruth {
    pub evaluation: Evaluation,
    pub disturbed: bool,
    pub disturbance: String,
    pub objects: Vec<ObjectTruth>,
}

/// Thresholds above which a fragile object counts as disturbed.
pub const DISTURB_MOVE_M: f64 = 0.005;
pub const DISTURB_TILT_RAD: f64 = 0.087;

/// A rendered wrist frame is valid for one (physics step, size, encoding).
type FrameKey = (u64, u32, ImageEncoding);

pub struct Episode {
    pub world: SimWorld,
    pub task: Task,
    pub scene: TaskScene,
    pub seed: u64,
    pub variation: Variation,
    last_frame: RefCell<Option<(FrameKey, Image)>>,
}

impl Episode {
    /// Builds the task's scene from `seed`, puts the robot at the demonstration start (holding the
    /// tool if the task starts grasped) and lets everything come to rest.
    pub fn reset(
        task: impl Into<Task>,
        seed: u64,
        variation: Variation,
        config: RobotConfig,
    ) -> Self {
        let task = task.into();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut b = SceneBuilder::new();
        if let Some(p) = variation.placement {
            b.placement = p;
        }
        let scene = task.build(&mut b, &mut rng);
        if variation.distractors > 0 {
            let main = b.objects[1].rest_pose;
            let n = variation.distractors.min(4);
            if variation.distractors_in_view {
                add_distractors_in_view(&mut b, &mut rng, &scene.start, n);
            } else {
                add_distractors(&mut b, &mut rng, &main, n);
            }
        }
        let mut world = b.finish(scene.start, config, seed);
        world.lighting = lighting_for(&mut rng, &variation);
        world.wrench_noise = variation.wrench_noise;
        if let Some((tool, width)) = scene.held {
            let in_hand = scene.start * variation.grasp.draw(seed) * scene.held_in_hand;
            world.place_object(tool, &in_hand);
            world.robot.gripper.command = Gripper::Close;
            world.robot.gripper.width = width;
            world.grasp(tool);
            // Fingers at the tool's width.
            world.set_gripper_width(width);
        }
        world.settle(0.3);
        world.time_s = 0.0;
        Self {
            world,
            task,
            scene,
            seed,
            variation,
            last_frame: RefCell::new(None),
        }
    }

    /// The wrist observation now. Nothing changes between physics steps, so a frame rendered
    /// at this step is reused (a camera polled faster than the world moves sees the same frame).
    pub fn capture(&self, size: u32, encoding: ImageEncoding) -> Observation {
        let key = (self.world.steps, size, encoding);
        let mut cache = self.last_frame.borrow_mut();
        let image = match cache.as_ref() {
            Some((k, img)) if *k == key => img.clone(),
            _ => {
                let cam = camera::wrist_camera(&self.world, size);
                let rgb = camera::render(&self.world, &cam);
                let img = camera::encode(size, size, rgb, encoding);
                *cache = Some((key, img.clone()));
                img
            }
        };
        Observation {
            state: self.world.robot_state(),
            wrist_rgb: image,
        }
    }

    /// The wrist camera's depth now (metres along the optical axis, 0 = no return), aligned
    /// with `capture`'s pixels at `size`.
    pub fn capture_depth(&self, size: u32) -> Vec<f32> {
        camera::render_depth(&self.world, &camera::wrist_camera(&self.world, size))
    }

    /// How many pixels of the wrist view at `size` each object fills, by index in
    /// `world.objects` (ground truth: the judge's and the tests').
    pub fn pixels_in_view(&self, size: u32) -> Vec<usize> {
        let cam = camera::wrist_camera(&self.world, size);
        let mut n = vec![0; self.world.objects.len()];
        for i in camera::render_objects(&self.world, &cam)
            .into_iter()
            .flatten()
        {
            n[i] += 1;
        }
        n
    }

    pub fn render_overview(&self, width: u32, height: u32, encoding: ImageEncoding) -> Image {
        let cam = camera::overview_camera(width, height);
        camera::encode(width, height, camera::render(&self.world, &cam), encoding)
    }

    /// Names of the scene's objects that ground truth reports (everything but the table).
    pub fn object_names(&self) -> Vec<String> {
        self.world
            .objects
            .iter()
            .filter(|o| o.name != "table")
            .map(|o| o.name.clone())
            .collect()
    }

    pub fn evaluate(&self) -> Evaluation {
        self.task.evaluate(&self.scene, &self.world)
    }

    pub fn ground_truth(&self) -> GroundTruth {
        let mut objects = Vec::new();
        let mut reasons = Vec::new();
        for (i, o) in self.world.objects.iter().enumerate() {
            if o.role == Role::Fixture && o.name == "table" {
                continue;
            }
            let pose = self.world.object_pose(i);
            let moved = (pose.translation.vector - o.rest_pose.translation.vector).norm();
            let rotated = o.rest_pose.rotation.angle_to(&pose.rotation);
            if matches!(o.role, Role::Fragile | Role::Distractor)
                && (moved > DISTURB_MOVE_M || rotated > DISTURB_TILT_RAD)
            {
                let tilt = (pose.rotation * Vector3::z()).angle(&Vector3::z());
                let what = if tilt > 0.5 { "toppled" } else { "moved" };
                reasons.push(format!(
                    "{} {what} ({:.1} mm, {:.1} deg)",
                    o.name,
                    moved * 1e3,
                    rotated.to_degrees()
                ));
            }
            objects.push(ObjectTruth {
                name: o.name.clone(),
                pose,
                moved_m: moved,
                rotated_rad: rotated,
            });
        }
        GroundTruth {
            evaluation: self.evaluate(),
            disturbed: !reasons.is_empty(),
            disturbance: reasons.join("; "),
            objects,
        }
    }
}

fn lighting_for(rng: &mut ChaCha8Rng, v: &Variation) -> Lighting {
    let mut l = Lighting::default();
    let j = v.lighting.clamp(0.0, 1.0);
    if j > 0.0 {
        let axis = miles::se3::random_unit_vector(rng);
        let angle = rng.random_range(0.0..=25f64.to_radians() * j);
        let r = nalgebra::UnitQuaternion::from_axis_angle(&axis, angle);
        let d = r * l.direction;
        l.direction = if d.z > 0.2 {
            d.normalize()
        } else {
            l.direction
        };
        l.intensity *= 1.0 + rng.random_range(-0.3..=0.3) * j;
        l.ambient *= 1.0 + rng.random_range(-0.25..=0.25) * j;
    }
    l.shadows = v.shadows;
    l.noise_std = v.camera_noise.max(0.0);
    l
}

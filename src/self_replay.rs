//! Self-Replay (Johns et al., "Coarse-to-Fine Imitation Learning"; seed
//! `self-replay-supplementary.txt`, Algorithms 1–3), over the same [`Robot`] trait as MILES.
//!
//! A multi-stage demonstration is cut into stages; each stage has a *bottleneck* pose (where
//! its object interaction starts) and the interaction itself (the demo's motion from there).
//! The robot teaches itself to reach every bottleneck: from random poses around it, it flies
//! back to the bottleneck with the optimal action known from proprioception, recording
//! (observation, action, stage, reached) — no human in the loop. At test time networks trained
//! on that data recognise the stage, reach its bottleneck closed loop until they say "reached",
//! and the demo's interaction is replayed from there.
//!
//! - [`segment_demonstration`]: stages from gripper events (default) or explicit marks.
//! - [`self_replay`] (Algorithm 1): one stage's reaching data.
//! - [`collect_stages`] (Algorithm 2): every stage in turn, replaying each interaction to get
//!   the scene into the next stage. Collection happens in one scene with no reset, so each
//!   flight ends with MILES' disturbance check at the bottleneck
//!   ([`check_env_disturbance`]): once the robot has moved an object, the rest of the round
//!   would teach the wrong scene, so the round stops there.
//! - [`solve_task`] (Algorithm 3): the test-time loop over [`StageNetworks`].

use std::future::Future;
use std::ops::Range;

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::action::action_from_pose;
use crate::dataset::{Episode, EpisodeKind, Frame};
use crate::interfaces::{InterfaceError, MotionOutcome, Perception, Robot};
use crate::robot::{Gripper, ImageEncoding, Observation};
use crate::se3::{
    Pose, SamplingRange, apply_relative, interpolate, is_identity, pose_error, relative_pose,
    sample_pose_within,
};
use crate::servo::{ServoConfig, ServoError, ServoImage, ServoOutcome, level_and_align};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct SelfReplayConfig {
    /// Segmentation: a stage's bottleneck is the last demo pose at least this far (m) before
    /// the pose of its gripper event; its interaction ends once the arm has moved this far
    /// (`retreat_m`) after the event.
    pub approach_m: f64,
    pub retreat_m: f64,
    /// Where Self-Replay samples its start states (the stage's workspace region): around a
    /// random pose of the demo's approach to the bottleneck (from where the previous stage's
    /// interaction ended, or the demo's start), within this range.
    pub region: SamplingRange,
    /// Plus a rotation about the world's vertical, uniform in ±`yaw_rad`: objects on a table
    /// turn about it (±15° in the task suite), while large tilts are neither needed nor seen
    /// well from a wrist camera.
    pub yaw_rad: f64,
    /// A sampled state is at most this far below the approach pose it is drawn around (its
    /// height uniform in [−`region_below_m`, +`region.translation_m`]): the objects lie below
    /// the demonstration's path, and a state beneath it puts the open fingers among them —
    /// stack_blocks' second pick, sampled around the path that starts 5 cm above the stack it
    /// has just built, knocked the top block off in its first flights.
    pub region_below_m: f64,
    /// Active Self-Replay: the networks' drive never goes below the lowest state sampling
    /// draws (the stage's approach less `region_below_m`); a step that would is kept at that
    /// height. Their drive is where the disturbances come from — on stack_blocks it pushes
    /// into the stack it has built. Off by default: in one stack_blocks run it cut the Active
    /// round's stops from 6 to 2, but the networks solved 3/20 and 1/20 validation episodes
    /// (0 / 3 distractors) against 5/20 and 5/20 without it (one run each).
    pub active_floor: bool,
    /// K, random start states per stage and re-training iteration.
    pub samples_per_stage: usize,
    /// The return flight: the optimal action toward the bottleneck, clipped to these per step.
    pub max_step_m: f64,
    pub max_step_rad: f64,
    /// The flight ends at the bottleneck within this distance and angle.
    pub arrive_m: f64,
    pub arrive_rad: f64,
    /// "Bottleneck reached": within this distance and angle (the classifier's label) — looser
    /// than the arrival, as loose as the interaction tolerates (a grasp does not need 1°).
    pub reached_m: f64,
    pub reached_rad: f64,
    /// Control period (s) of the return flight and of the test-time loop.
    pub control_period_s: f64,
    /// A return flight that has not arrived after this many steps is cut.
    pub max_return_steps: usize,
    /// Speed (m/s) of the free moves: to the sampled state, and replayed interactions.
    pub move_speed: f64,
    /// Test time: this many consecutive "reached" predictions start the interaction.
    pub reached_steps: usize,
    /// Test time: "reached" when the classifier's probability is at least this and the
    /// reaching action is at most `reached_max_action_m` long and turns at most
    /// `reached_max_action_rad`. 0.4, not 0.5: the loss up-weights the rare "reached" frames, yet
    /// in scenes the network has not seen P(reached) runs lower; on validation seeds
    /// (11000–11019, pick_and_place) 0.2–0.4 solved 10–11 of 20 and 0.5 solved 6.
    pub reached_probability: f64,
    pub reached_max_action_m: f64,
    pub reached_max_action_rad: f64,
    /// Test time: give up after this many control steps in all.
    pub max_steps: usize,
    /// Test time: the reaching policy has come to rest — its action under
    /// `converged_action_m` per axis and `converged_action_rad` for this many steps in a row —
    /// counts as "reached" too (MILES' stop rule; 0 = off, the classifier alone). In scenes it
    /// has not seen, the classifier's P(reached) can stay near 0 where the policy has settled
    /// 5–25 mm from the bottleneck; the interaction from there often still works.
    pub converged_steps: usize,
    pub converged_action_m: f64,
    pub converged_action_rad: f64,
    /// Test time: take the reaching action's height from the demonstration instead of the
    /// network — step toward the bottleneck's height in the robot's base frame (clipped to
    /// `max_step_m`), keep the network's horizontal motion and rotation. Objects rest on a
    /// fixed table, so a bottleneck's height carries over from the demo, while a monocular
    /// wrist camera judges height worst: without this the network drove the arm 40–75 mm
    /// below the bottleneck in scenes it had not seen.
    pub height_from_demo: bool,
    /// With `height_from_demo`: the arm goes down toward the bottleneck's height only while
    /// the network's horizontal motion is under this (m; 0 = always) — it comes in from above,
    /// as the demonstration did. Stepping down at once took the open fingers across the stack
    /// stack_blocks had just built on the way to its second pick (the demo's straight line
    /// from above the stack stays over it), knocking the green block off.
    pub descend_within_m: f64,
    /// Test time: the recognised stage is at most one past the furthest stage whose
    /// interaction the robot has replayed — a stage's bottleneck comes after the previous
    /// stage's interaction, and the robot knows which it has done — while going back stays
    /// possible (a missed grasp). stack_blocks' two picks look alike from above, and the stage
    /// head sent the arm to the second pick before the first. Off = the seed's plain argmax.
    pub stages_in_order: bool,
    /// Test time: when the stage just replayed is recognised again (a missed grasp), the arm
    /// first moves to a fresh random state of that stage's region (`sample_state`) and
    /// reaches from there: from where the miss left it, the networks see nearly the same
    /// view and lead it back to nearly the same wrong spot, pushing the object a little each
    /// try (pick_and_place's main failure). On pick_and_place's validation seeds: 18/20 and
    /// 17/20 (0 / 3 distractors) against 17/20 and 16/20 for one set of networks, no change
    /// for another that never missed a grasp there.
    pub retry_from_sample: bool,
    /// Test time, beyond the seed: once "reached", servo the wrist image onto the
    /// demonstration's image at the bottleneck ([`crate::servo::align_to_reference`], DOME's
    /// fine alignment) before the interaction is replayed — the reach ends 5–15 mm off in
    /// scenes the networks have not seen, and a stack tolerates about 12 mm in all. Needs the
    /// bottleneck images (`solve_task`'s `references`); without them it does nothing.
    pub fine_align: bool,
    pub servo: ServoConfig,
    /// Collection, beyond the seed: after a stage whose interaction picks an object up, the
    /// robot puts it down again this many times, each time moved within `relocation` (planar:
    /// x, y and a turn about the vertical through the grasp point), and collects the stage once
    /// more in each of those scenes before picking it up again (`relocation.rotation_rad` is
    /// the turn about the vertical). In one demo scene the object, the table, the tray and the
    /// room keep one layout, so a network may servo on any of them; scenes the robot makes
    /// itself (it knows where it put the object) break that tie. 0 = the seed's Algorithm 2;
    /// off by default (one validation run with 2 was no better, see the README).
    pub relocations: usize,
    pub relocation: SamplingRange,
    /// Collection: the scene counts as disturbed when the DINO mean patch similarity of the
    /// wrist image at the bottleneck, after a flight, to the one taken there when the stage
    /// started is below this (MILES' θ); 0 turns the check off. Active Self-Replay's
    /// network-driven flights can push the object, and collection has no reset.
    pub theta: f64,
    pub seed: u64,
}

impl Default for SelfReplayConfig {
    fn default() -> Self {
        Self {
            approach_m: 0.05,
            retreat_m: 0.05,
            // The best of the settings tried on pick_and_place (see the README): 15° about
            // a random axis, no separate yaw; arrival = "reached" = 3 mm / 1.5°.
            region: SamplingRange {
                translation_m: 0.05,
                rotation_rad: 15f64.to_radians(),
            },
            yaw_rad: 0.0,
            region_below_m: 0.01,
            active_floor: false,
            samples_per_stage: 150,
            max_step_m: 0.01,
            max_step_rad: 3f64.to_radians(),
            arrive_m: 0.003,
            arrive_rad: 1.5f64.to_radians(),
            reached_m: 0.003,
            reached_rad: 1.5f64.to_radians(),
            control_period_s: 0.1,
            max_return_steps: 60,
            move_speed: 0.06,
            reached_steps: 2,
            reached_probability: 0.4,
            reached_max_action_m: 0.004,
            reached_max_action_rad: std::f64::consts::PI,
            max_steps: 400,
            converged_steps: 15,
            converged_action_m: 0.001,
            converged_action_rad: 0.5f64.to_radians(),
            height_from_demo: true,
            descend_within_m: 0.006,
            stages_in_order: true,
            retry_from_sample: true,
            fine_align: true,
            servo: ServoConfig::default(),
            relocations: 0,
            relocation: SamplingRange {
                translation_m: 0.03,
                rotation_rad: 15f64.to_radians(),
            },
            theta: 0.94,
            seed: 0,
        }
    }
}

#[derive(Debug, Error)]
pub enum SelfReplayError {
    #[error("robot: {0}")]
    Robot(#[from] InterfaceError),
    #[error("{0}")]
    Invalid(String),
    #[error("the dataset sink refused an episode: {0}")]
    Sink(String),
    #[error("perception: {0}")]
    Perception(InterfaceError),
    #[error("fine alignment: {0}")]
    Servo(#[from] ServoError),
}

/// One stage of a task: its bottleneck and the demo's interaction from there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stage {
    pub index: u32,
    /// The demo frame the bottleneck was taken from, and the one where the interaction ends.
    pub bottleneck_frame: usize,
    pub end_frame: usize,
    pub bottleneck: Pose,
    /// The demo's free-space approach to the bottleneck (what the reaching policy replaces):
    /// poses from the previous stage's end (or the demo's start) to the bottleneck.
    pub approach: Vec<Pose>,
    /// The gripper state while reaching this bottleneck (e.g. closed when carrying an object).
    pub gripper: Gripper,
    /// The interaction's poses, bottleneck first, with still frames dropped (gripper changes
    /// kept), and the gripper at each.
    pub interaction: Vec<(Pose, Gripper)>,
}

impl Stage {
    /// The interaction as relative actions between its consecutive poses (what is replayed).
    pub fn interaction_actions(&self) -> Vec<(Pose, Gripper)> {
        self.interaction
            .windows(2)
            .map(|w| (relative_pose(&w[0].0, &w[1].0), w[1].1))
            .collect()
    }
}

fn distance(a: &Observation, b: &Observation) -> f64 {
    pose_error(&a.state.ee_pose, &b.state.ee_pose).translation_m
}

/// Cuts a demonstration into stages. With `marks` (the frame index where each stage's
/// interaction starts, as a user or a scripted demonstrator knows it), the bottlenecks are
/// those frames; without, each gripper event makes a stage whose bottleneck is the last frame
/// `approach_m` away from the event. A stage's interaction ends `retreat_m` after its (first)
/// gripper event, or where the next stage starts; the last one ends with the demo.
pub fn segment_demonstration(
    frames: &[Observation],
    marks: Option<&[usize]>,
    cfg: &SelfReplayConfig,
) -> Result<Vec<Stage>, SelfReplayError> {
    if frames.len() < 2 {
        return Err(SelfReplayError::Invalid(
            "a demonstration needs at least two frames".into(),
        ));
    }
    let events: Vec<usize> = (1..frames.len())
        .filter(|&i| frames[i].state.gripper != frames[i - 1].state.gripper)
        .collect();
    let retreat_end = |event: usize, limit: usize| {
        (event + 1..limit)
            .find(|&j| distance(&frames[j], &frames[event]) >= cfg.retreat_m - 1e-9)
            .unwrap_or(limit.saturating_sub(1).max(event))
    };
    let mut spans: Vec<(usize, usize)> = vec![];
    match marks {
        Some(marks) => {
            if marks.is_empty() {
                return Err(SelfReplayError::Invalid("no stage marks".into()));
            }
            if marks.windows(2).any(|w| w[0] >= w[1]) || marks[marks.len() - 1] >= frames.len() {
                return Err(SelfReplayError::Invalid(format!(
                    "stage marks {marks:?} must increase and lie within the {} frames",
                    frames.len()
                )));
            }
            for (n, &b) in marks.iter().enumerate() {
                let next = marks.get(n + 1).copied();
                let end = match next {
                    None => frames.len() - 1,
                    Some(next) => match events.iter().find(|&&e| e >= b && e < next) {
                        Some(&e) => retreat_end(e, next + 1).min(next),
                        None => next,
                    },
                };
                spans.push((b, end));
            }
        }
        None => {
            if events.is_empty() {
                return Err(SelfReplayError::Invalid(
                    "the demonstration has no gripper event to cut stages at; give stage marks"
                        .into(),
                ));
            }
            let mut floor = 0;
            for (n, &e) in events.iter().enumerate() {
                let b = (floor..e)
                    .rev()
                    .find(|&j| distance(&frames[j], &frames[e]) >= cfg.approach_m - 1e-9)
                    .unwrap_or(floor);
                let end = match events.get(n + 1) {
                    None => frames.len() - 1,
                    Some(&next) => retreat_end(e, next),
                };
                spans.push((b, end));
                floor = end;
            }
        }
    }
    let starts: Vec<usize> = std::iter::once(0)
        .chain(spans.iter().map(|s| s.1))
        .collect();
    Ok(spans
        .into_iter()
        .enumerate()
        .map(|(n, (b, end))| {
            let from = starts[n].min(b);
            let mut interaction: Vec<(Pose, Gripper)> = vec![];
            for o in &frames[b..=end] {
                let (p, g) = (o.state.ee_pose, o.state.gripper);
                let keep = match interaction.last() {
                    None => true,
                    Some(&(lp, lg)) => {
                        let e = pose_error(&lp, &p);
                        g != lg || e.translation_m > 3e-4 || e.rotation_rad > 0.2f64.to_radians()
                    }
                };
                if keep {
                    interaction.push((p, g));
                }
            }
            Stage {
                index: n as u32,
                bottleneck_frame: b,
                end_frame: end,
                bottleneck: frames[b].state.ee_pose,
                approach: frames[from..=b].iter().map(|o| o.state.ee_pose).collect(),
                gripper: frames[b].state.gripper,
                interaction,
            }
        })
        .collect())
}

/// "Sample a state in the robot workspace": a pose within the region around a random pose of
/// the stage's approach — so the data covers wherever the previous stage (or the start) leaves
/// the arm, not only the bottleneck's neighbourhood.
pub fn sample_state<R: Rng + ?Sized>(stage: &Stage, cfg: &SelfReplayConfig, rng: &mut R) -> Pose {
    let around = if stage.approach.is_empty() {
        stage.bottleneck
    } else {
        stage.approach[rng.random_range(0..stage.approach.len())]
    };
    let mut p = sample_pose_within(&around, &cfg.region, rng);
    let below = cfg.region_below_m.min(cfg.region.translation_m);
    if below < cfg.region.translation_m {
        p.translation.vector.z =
            around.translation.vector.z + rng.random_range(-below..=cfg.region.translation_m);
    }
    if cfg.yaw_rad > 0.0 {
        let yaw = rng.random_range(-cfg.yaw_rad..=cfg.yaw_rad);
        p.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * p.rotation;
    }
    p
}

/// The lowest height `sample_state` draws for this stage: below it lie the objects.
pub fn sampling_floor(stage: &Stage, cfg: &SelfReplayConfig) -> f64 {
    let lowest = stage
        .approach
        .iter()
        .chain(std::iter::once(&stage.bottleneck))
        .map(|p| p.translation.vector.z)
        .fold(f64::INFINITY, f64::min);
    lowest - cfg.region_below_m.min(cfg.region.translation_m)
}

/// The action from `current`, its target raised to `floor` if it would end below it (and
/// kept where it is if it is below already): horizontal motion and rotation unchanged.
pub fn keep_above(current: &Pose, action: &Pose, floor: f64) -> Pose {
    let mut target = apply_relative(current, action);
    let floor = floor.min(current.translation.z);
    if target.translation.z < floor {
        target.translation.z = floor;
    }
    relative_pose(current, &target)
}

/// "Compute the optimal action as s_bottleneck − s_t": the relative transform to the
/// bottleneck, clipped to one control step (the same fraction of translation and rotation, so
/// the flight is straight).
pub fn compute_optimal_action(current: &Pose, bottleneck: &Pose, cfg: &SelfReplayConfig) -> Pose {
    let full = relative_pose(current, bottleneck);
    let t = full.translation.vector.norm();
    let r = full.rotation.angle();
    let scale = (cfg.max_step_m / t.max(1e-12))
        .min(cfg.max_step_rad / r.max(1e-12))
        .min(1.0);
    interpolate(&Pose::identity(), &full, scale)
}

/// True when the flight has arrived at the bottleneck.
pub fn arrived(current: &Pose, bottleneck: &Pose, cfg: &SelfReplayConfig) -> bool {
    let e = pose_error(current, bottleneck);
    e.translation_m <= cfg.arrive_m && e.rotation_rad <= cfg.arrive_rad
}

/// True when `current` is near enough the bottleneck to start the interaction (the "reached"
/// label).
pub fn bottleneck_reached(current: &Pose, bottleneck: &Pose, cfg: &SelfReplayConfig) -> bool {
    let e = pose_error(current, bottleneck);
    e.translation_m <= cfg.reached_m && e.rotation_rad <= cfg.reached_rad
}

/// One labelled frame of Self-Replay data.
fn frame(o: &Observation, action: &Pose, gripper: Gripper, stage: u32, reached: bool) -> Frame {
    let p = &o.state.ee_pose;
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    Frame {
        rgb: o.wrist_rgb.data.clone(),
        wrench: o.state.wrench.to_array().map(|v| v as f32),
        ee_pose: [t.x, t.y, t.z, q.i, q.j, q.k, q.w].map(|v| v as f32),
        action: action_from_pose(action, gripper).map(|v| v as f32),
        stage,
        reached,
    }
}

/// What a Self-Replay collection tells whoever watches it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SelfReplayEvent {
    StageStarted {
        stage: u32,
        of: u32,
    },
    Trajectory {
        stage: u32,
        sample: usize,
        frames: usize,
        reached: bool,
    },
    /// Active Self-Replay: where the networks' drive from a sampled state ended, and how far
    /// that was from the bottleneck (the robot knows both poses).
    NetworkStopped {
        stage: u32,
        sample: usize,
        steps: usize,
        said_reached: bool,
        error_mm: f64,
        error_deg: f64,
    },
    /// The arm could not get to the sampled state (force limit, workspace): skipped.
    SampleRefused {
        stage: u32,
        sample: usize,
        outcome: MotionOutcome,
    },
    InteractionReplayed {
        stage: u32,
        actions: usize,
    },
    /// `relocations`: the stage's object was put down moved by this much (mm, degrees about the
    /// vertical) from where the demonstration had it, and the stage is collected there again.
    Relocated {
        stage: u32,
        scene: usize,
        offset_mm: f64,
        yaw_deg: f64,
    },
    /// A relocation's move was refused or stopped: the round stops.
    RelocationFailed {
        stage: u32,
        scene: usize,
        why: String,
    },
    /// Back at the bottleneck the scene no longer looks as when the stage started: this
    /// flight is dropped and the round stops (later stages would start from a wrong scene).
    Disturbed {
        stage: u32,
        sample: usize,
        similarity: f64,
    },
}

/// Where collected episodes go (the orchestrator writes them to a dataset as they come).
pub trait SelfReplaySink: Send {
    fn event(&mut self, event: SelfReplayEvent);
    fn keep(&mut self, episode: Episode) -> Result<(), SelfReplayError>;
}

/// Outcome of one stage's collection.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageCollection {
    pub trajectories: usize,
    pub reached: usize,
    pub refused: usize,
    pub frames: usize,
    /// Active Self-Replay only: where the current networks, driving from the sampled state,
    /// stopped at the bottleneck (`network_reached`), said "reached" too far from it
    /// (`network_false_reached`), or never said it (`network_lost`).
    pub network_reached: usize,
    pub network_false_reached: usize,
    pub network_lost: usize,
    /// The sample after whose flight the disturbance check fired (that flight was dropped),
    /// and the similarity it measured.
    #[serde(default)]
    pub disturbed: Option<(usize, f64)>,
    /// Scenes made by putting the stage's object down elsewhere (`relocations`) and collected
    /// (their counts are in the fields above), and why a relocation failed, if one did: the
    /// scene is then unknown, and the round stops as after a disturbance.
    #[serde(default)]
    pub relocated_scenes: usize,
    #[serde(default)]
    pub relocation_failed: Option<String>,
    /// How often the stage was stopped by a disturbance and its collection resumed after a
    /// reset of the scene (the stop itself is in the collection's disturbance list).
    #[serde(default)]
    pub resumed: usize,
}

impl StageCollection {
    /// The round cannot go on in this scene (a disturbance, or a relocation that failed).
    pub fn stopped(&self) -> bool {
        self.disturbed.is_some() || self.relocation_failed.is_some()
    }

    /// Adds a relocated scene's collection to the stage's.
    fn absorb(&mut self, more: StageCollection) {
        self.add(more);
        self.relocated_scenes += 1;
    }

    /// Adds the rest of the stage, collected after a reset (see [`Resume`]), to what was
    /// collected before it: the counts add up, and whether the stage stopped is the rest's.
    pub fn resumed_with(&mut self, more: StageCollection) {
        self.add(more);
        self.resumed += 1;
    }

    fn add(&mut self, more: StageCollection) {
        self.trajectories += more.trajectories;
        self.reached += more.reached;
        self.refused += more.refused;
        self.frames += more.frames;
        self.network_reached += more.network_reached;
        self.network_false_reached += more.network_false_reached;
        self.network_lost += more.network_lost;
        self.disturbed = more.disturbed;
        self.relocated_scenes += more.relocated_scenes;
        self.relocation_failed = more.relocation_failed;
        self.resumed += more.resumed;
    }
}

/// The return flight: from the observation `o`, the optimal action toward the bottleneck until
/// it is reached (or `max_return_steps`), every step recorded. True when it got there.
async fn fly_back<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    cfg: &SelfReplayConfig,
    mut o: Observation,
    frames: &mut Vec<Frame>,
) -> Result<bool, SelfReplayError> {
    for _ in 0..cfg.max_return_steps {
        let s_t = o.state.ee_pose;
        let reached = bottleneck_reached(&s_t, &stage.bottleneck, cfg);
        let there = arrived(&s_t, &stage.bottleneck, cfg);
        let a_t = if there {
            Pose::identity()
        } else {
            compute_optimal_action(&s_t, &stage.bottleneck, cfg)
        };
        frames.push(frame(&o, &a_t, stage.gripper, stage.index, reached));
        if there {
            return Ok(true);
        }
        match control_step(robot, a_t, stage.gripper, cfg).await? {
            Some(next) => o = next,
            None => break,
        }
    }
    Ok(false)
}

/// One control step of a flight; `None` when the flight must end there (the arm refused the
/// target — out of its workspace — or stopped on a safety limit).
async fn control_step<R: Robot>(
    robot: &mut R,
    action: Pose,
    gripper: Gripper,
    cfg: &SelfReplayConfig,
) -> Result<Option<Observation>, SelfReplayError> {
    match robot
        .apply_action(action, gripper, cfg.control_period_s)
        .await
    {
        Ok((r, _))
            if matches!(
                r.outcome,
                MotionOutcome::ForceLimit | MotionOutcome::WorkspaceLimit
            ) =>
        {
            Ok(None)
        }
        Ok((_, next)) => Ok(Some(next)),
        Err(InterfaceError::Rejected(_)) => Ok(None),
        Err(e) => Err(e.into()),
    }
}

/// Moves to a sampled state; false (and back to the bottleneck) when the arm refuses.
async fn go_to_sample<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    cfg: &SelfReplayConfig,
    s_r: Pose,
    sample: usize,
    out: &mut StageCollection,
    sink: &mut impl SelfReplaySink,
) -> Result<bool, SelfReplayError> {
    // A state outside the arm's workspace (below the table, say) is refused like one the arm
    // cannot reach.
    let outcome = match robot.move_to(s_r, stage.gripper, cfg.move_speed).await {
        Ok(moved) => moved.outcome,
        Err(InterfaceError::Rejected(_)) => MotionOutcome::WorkspaceLimit,
        Err(e) => return Err(e.into()),
    };
    if matches!(
        outcome,
        MotionOutcome::Settled | MotionOutcome::Stalled | MotionOutcome::Timeout
    ) {
        return Ok(true);
    }
    out.refused += 1;
    sink.event(SelfReplayEvent::SampleRefused {
        stage: stage.index,
        sample,
        outcome,
    });
    robot
        .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
        .await?;
    Ok(false)
}

/// The perception reference for a stage's scene: the wrist image at its bottleneck when the
/// stage's collection starts.
pub fn reference_id(stage: &Stage) -> String {
    format!("self-replay-bottleneck-{}", stage.index)
}

/// Takes the stage's reference image at the bottleneck (the arm is there).
pub async fn set_bottleneck_reference<R: Robot, P: Perception>(
    robot: &mut R,
    perception: &mut P,
    stage: &Stage,
) -> Result<(), SelfReplayError> {
    let o = robot.observe().await?;
    perception
        .set_reference(&reference_id(stage), &o.wrist_rgb)
        .await
        .map_err(SelfReplayError::Perception)
}

/// MILES' Algorithm 5 at the bottleneck: settle there, and compare the wrist image with the
/// stage's reference. True (with the mean patch similarity) when the scene was disturbed.
pub async fn check_env_disturbance<R: Robot, P: Perception>(
    robot: &mut R,
    perception: &mut P,
    stage: &Stage,
    cfg: &SelfReplayConfig,
) -> Result<(bool, f64), SelfReplayError> {
    robot
        .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
        .await?;
    let o = robot.observe().await?;
    let mut sim = perception
        .similarity(&reference_id(stage), &o.wrist_rgb)
        .await
        .map_err(SelfReplayError::Perception)?;
    sim.threshold = cfg.theta;
    Ok((crate::vision::check_env_disturbance(&sim), sim.mean))
}

/// The check after a flight (when `theta` > 0); on a disturbance records it and says stop.
async fn disturbed_after<R: Robot, P: Perception>(
    robot: &mut R,
    perception: &mut P,
    stage: &Stage,
    cfg: &SelfReplayConfig,
    sample: usize,
    out: &mut StageCollection,
    sink: &mut impl SelfReplaySink,
) -> Result<bool, SelfReplayError> {
    if cfg.theta <= 0.0 {
        return Ok(false);
    }
    let (disturbed, similarity) = check_env_disturbance(robot, perception, stage, cfg).await?;
    if disturbed {
        out.disturbed = Some((sample, similarity));
        sink.event(SelfReplayEvent::Disturbed {
            stage: stage.index,
            sample,
            similarity,
        });
    }
    Ok(disturbed)
}

/// Hands a recorded trajectory to the sink, and gets the arm to the bottleneck if the flight
/// did not.
#[allow(clippy::too_many_arguments)]
async fn keep_trajectory<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    task: &str,
    cfg: &SelfReplayConfig,
    sample: usize,
    frames: Vec<Frame>,
    reached: bool,
    size: (u32, u32),
    out: &mut StageCollection,
    sink: &mut impl SelfReplaySink,
) -> Result<(), SelfReplayError> {
    out.trajectories += 1;
    out.reached += usize::from(reached);
    out.frames += frames.len();
    sink.event(SelfReplayEvent::Trajectory {
        stage: stage.index,
        sample,
        frames: frames.len(),
        reached,
    });
    sink.keep(Episode {
        index: 0,
        kind: EpisodeKind::SelfReplay,
        task: task.into(),
        waypoint: Some(stage.index),
        width: size.0,
        height: size.1,
        fps: (1.0 / cfg.control_period_s) as f32,
        frames,
    })?;
    if !reached {
        robot
            .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
            .await?;
    }
    Ok(())
}

fn image_size(o: &Observation) -> Result<(u32, u32), SelfReplayError> {
    if o.wrist_rgb.encoding != ImageEncoding::Rgb8 {
        return Err(SelfReplayError::Invalid(
            "Self-Replay records RGB8 wrist images".into(),
        ));
    }
    Ok((o.wrist_rgb.width, o.wrist_rgb.height))
}

/// Algorithm 1 (Self-Replay) for one stage: for each of the `samples` (K in all, the rest of
/// them for a stage resumed after a reset), move to a random state around the stage's
/// approach, then fly back to the bottleneck with the optimal action, recording (o_t, a_t)
/// with the stage and "reached" labels. The arm ends at the bottleneck.
#[allow(clippy::too_many_arguments)]
pub async fn self_replay<R: Robot, P: Perception, G: Rng + Send>(
    robot: &mut R,
    perception: &mut P,
    stage: &Stage,
    samples: Range<usize>,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<StageCollection, SelfReplayError> {
    let mut out = StageCollection::default();
    for sample in samples {
        let s_r = sample_state(stage, cfg, rng);
        if !go_to_sample(robot, stage, cfg, s_r, sample, &mut out, sink).await? {
            continue;
        }
        let o = robot.observe().await?;
        let size = image_size(&o)?;
        let mut frames = vec![];
        let reached = fly_back(robot, stage, cfg, o, &mut frames).await?;
        if disturbed_after(robot, perception, stage, cfg, sample, &mut out, sink).await? {
            break;
        }
        keep_trajectory(
            robot, stage, task, cfg, sample, frames, reached, size, &mut out, sink,
        )
        .await?;
    }
    Ok(out)
}

/// Active Self-Replay for one stage (a re-training iteration): from random states the current
/// networks drive, and every state they visit is recorded with the optimal action there (the
/// robot knows its pose and the bottleneck's); where they stop short — "reached" said too far
/// from the bottleneck, or never said — the optimal flight from there is recorded too. So the
/// new data lies where the networks go, and most of it where they fail.
#[allow(clippy::too_many_arguments)]
pub async fn active_self_replay<R: Robot, N: StageNetworks, P: Perception, G: Rng + Send>(
    robot: &mut R,
    networks: &mut N,
    perception: &mut P,
    stage: &Stage,
    samples: Range<usize>,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<StageCollection, SelfReplayError> {
    let mut out = StageCollection::default();
    for sample in samples {
        let s_r = sample_state(stage, cfg, rng);
        if !go_to_sample(robot, stage, cfg, s_r, sample, &mut out, sink).await? {
            continue;
        }
        let mut o = robot.observe().await?;
        let size = image_size(&o)?;
        let mut frames = vec![];
        let mut said_reached = false;
        let mut steps = 0;
        for _ in 0..cfg.max_return_steps {
            steps += 1;
            let s_t = o.state.ee_pose;
            let truly = bottleneck_reached(&s_t, &stage.bottleneck, cfg);
            let optimal = if arrived(&s_t, &stage.bottleneck, cfg) {
                Pose::identity()
            } else {
                compute_optimal_action(&s_t, &stage.bottleneck, cfg)
            };
            let inf = networks.infer(&o).await?;
            // Every visited state, labelled with the truth — a false "reached" included.
            frames.push(frame(&o, &optimal, stage.gripper, stage.index, truly));
            if says_reached(&inf, cfg) {
                said_reached = true;
                break;
            }
            let action = if cfg.active_floor {
                keep_above(&s_t, &inf.action, sampling_floor(stage, cfg))
            } else {
                inf.action
            };
            // The networks may steer out of the workspace: their drive ends there.
            match control_step(robot, action, stage.gripper, cfg).await? {
                Some(next) => o = next,
                None => break,
            }
        }
        let there = bottleneck_reached(&o.state.ee_pose, &stage.bottleneck, cfg);
        let e = pose_error(&o.state.ee_pose, &stage.bottleneck);
        sink.event(SelfReplayEvent::NetworkStopped {
            stage: stage.index,
            sample,
            steps,
            said_reached,
            error_mm: e.translation_mm(),
            error_deg: e.rotation_deg(),
        });
        match (said_reached, there) {
            (true, true) => out.network_reached += 1,
            (true, false) => out.network_false_reached += 1,
            (false, _) => out.network_lost += 1,
        }
        // The flight records the state the networks stopped in again, as its first frame.
        frames.pop();
        let reached = fly_back(robot, stage, cfg, o, &mut frames).await?;
        if disturbed_after(robot, perception, stage, cfg, sample, &mut out, sink).await? {
            break;
        }
        keep_trajectory(
            robot, stage, task, cfg, sample, frames, reached, size, &mut out, sink,
        )
        .await?;
    }
    Ok(out)
}

/// A scripted move (an interaction's, a relocation's) that ended like this must not go on.
fn stops_interaction(outcome: MotionOutcome) -> bool {
    matches!(
        outcome,
        MotionOutcome::ForceLimit | MotionOutcome::WorkspaceLimit | MotionOutcome::Stopped
    )
}

/// "Replicate object interaction": the stage's demo actions, replayed open loop from `start`
/// (where the demo went relative to its bottleneck, the arm goes relative to `start`).
/// Returns how many actions ran and why it stopped early, if it did (a safety stop, or a
/// target the arm refuses — below the table, say, when replayed from a bad start).
pub async fn replay_interaction<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    start: Pose,
    speed: f64,
) -> Result<(usize, Option<String>), SelfReplayError> {
    let mut target = start;
    let mut done = 0;
    for (a, g) in stage.interaction_actions() {
        target *= a;
        let r = match robot.move_to(target, g, speed).await {
            Ok(r) => r,
            Err(InterfaceError::Rejected(m)) => return Ok((done, Some(format!("refused: {m}")))),
            Err(e) => return Err(e.into()),
        };
        done += 1;
        if stops_interaction(r.outcome) {
            return Ok((done, Some(format!("{:?}", r.outcome))));
        }
    }
    Ok((done, None))
}

/// `height_from_demo`: the action with its vertical component replaced by a clipped step
/// toward the bottleneck's height (world frame; the action itself is in the EE frame) — a
/// step down only once the horizontal motion is under `descend_within_m`.
pub fn hold_bottleneck_height(
    current: &Pose,
    action: &Pose,
    bottleneck: &Pose,
    cfg: &SelfReplayConfig,
) -> Pose {
    let mut target = apply_relative(current, action);
    let mut dz = bottleneck.translation.z - current.translation.z;
    let across = (target.translation.vector - current.translation.vector)
        .xy()
        .norm();
    if dz < 0.0 && cfg.descend_within_m > 0.0 && across > cfg.descend_within_m {
        dz = 0.0;
    }
    target.translation.z = current.translation.z + dz.clamp(-cfg.max_step_m, cfg.max_step_m);
    relative_pose(current, &target)
}

/// The test-time controller's reading of the networks at pose `at`: their inference, with the
/// height taken from the demo when `height_from_demo` is on. (Active Self-Replay drives with
/// the networks' own action: with the held height there too, one validation run solved 3/20
/// against 14/20 — not told apart from run-to-run spread, so the measured setting stays.)
pub fn controller_inference(
    mut inf: StageInference,
    at: &Pose,
    stage: &Stage,
    cfg: &SelfReplayConfig,
) -> StageInference {
    if cfg.height_from_demo {
        inf.action = hold_bottleneck_height(at, &inf.action, &stage.bottleneck, cfg);
    }
    inf
}

/// The networks' verdict "bottleneck reached": the classifier says so and the reaching policy
/// agrees (its action is nearly still — the optimal action shrinks only near the bottleneck).
pub fn says_reached(inf: &StageInference, cfg: &SelfReplayConfig) -> bool {
    inf.reached >= cfg.reached_probability
        && inf.action.translation.vector.norm() <= cfg.reached_max_action_m
        && inf.action.rotation.angle() <= cfg.reached_max_action_rad
}

/// Where a round of collection starts. After a disturbance the scene is reset to the
/// demonstration's, and the round goes on from `stage`: the stages before it are passed
/// through by replaying their interactions, and `stage` draws its samples from `sample` on
/// (those before it were collected before the reset).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resume {
    pub stage: usize,
    pub sample: usize,
}

impl Resume {
    /// From the first sample of `stage`.
    pub fn at_stage(stage: usize) -> Self {
        Self { stage, sample: 0 }
    }
}

/// Algorithm 2: for each stage, collect its data through Self-Replay, go to its bottleneck,
/// replicate the interaction, proceed to the next stage. The scene must be as the
/// demonstration found it (one environment reset) and stays untouched by anyone else.
/// With `from` past the start, the stages before it are only passed through (bottleneck,
/// interaction): after a reset, collection picks up where a disturbance stopped it.
#[allow(clippy::too_many_arguments)]
pub async fn collect_stages<R: Robot, P: Perception, G: Rng + Send>(
    robot: &mut R,
    perception: &mut P,
    stages: &[Stage],
    from: Resume,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<Vec<StageCollection>, SelfReplayError> {
    collect_stages_with::<R, NoNetworks, P, G>(
        robot, None, perception, stages, from, task, cfg, rng, sink,
    )
    .await
}

/// Algorithm 2 with Active Self-Replay's collection ([`active_self_replay`]) per stage: one
/// re-training iteration's data, gathered where the current networks go.
#[allow(clippy::too_many_arguments)]
pub async fn collect_stages_active<R: Robot, N: StageNetworks, P: Perception, G: Rng + Send>(
    robot: &mut R,
    networks: &mut N,
    perception: &mut P,
    stages: &[Stage],
    from: Resume,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<Vec<StageCollection>, SelfReplayError> {
    collect_stages_with(
        robot,
        Some(networks),
        perception,
        stages,
        from,
        task,
        cfg,
        rng,
        sink,
    )
    .await
}

/// No networks: plain Self-Replay.
enum NoNetworks {}

impl StageNetworks for NoNetworks {
    async fn infer(&mut self, _: &Observation) -> Result<StageInference, InterfaceError> {
        match *self {}
    }
}

#[allow(clippy::too_many_arguments)]
async fn collect_stages_with<R: Robot, N: StageNetworks, P: Perception, G: Rng + Send>(
    robot: &mut R,
    mut networks: Option<&mut N>,
    perception: &mut P,
    stages: &[Stage],
    from: Resume,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<Vec<StageCollection>, SelfReplayError> {
    let mut out = vec![];
    // Stages before `from.stage` (collected before a reset) only bring the scene to the first
    // stage to collect: their bottleneck, their interaction.
    for stage in &stages[..from.stage.min(stages.len())] {
        robot
            .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
            .await?;
        let (actions, _) =
            replay_interaction(robot, stage, stage.bottleneck, cfg.move_speed).await?;
        sink.event(SelfReplayEvent::InteractionReplayed {
            stage: stage.index,
            actions,
        });
    }
    for (i, stage) in stages.iter().enumerate().skip(from.stage) {
        sink.event(SelfReplayEvent::StageStarted {
            stage: stage.index,
            of: stages.len() as u32,
        });
        let first = if i == from.stage { from.sample } else { 0 };
        let mut c = collect_stage_scene(
            robot,
            networks.as_deref_mut(),
            perception,
            stage,
            first.min(cfg.samples_per_stage)..cfg.samples_per_stage,
            task,
            cfg,
            rng,
            sink,
        )
        .await?;
        // The object may have moved: the interaction and the later stages would start from a
        // scene the demonstration never showed.
        if !c.stopped() {
            replay_stage_interaction(robot, stage, cfg, sink).await?;
        }
        // `relocations`: the object is in the gripper now; put it down elsewhere, collect the
        // stage there, pick it up again.
        if let Some(grasp) = picks_up(stage).filter(|_| !c.stopped()) {
            collect_relocated_scenes(
                robot,
                networks.as_deref_mut(),
                perception,
                stage,
                grasp,
                &mut c,
                task,
                cfg,
                rng,
                sink,
            )
            .await?;
        }
        let stopped = c.stopped();
        out.push(c);
        if stopped {
            break;
        }
    }
    Ok(out)
}

/// `relocations` scenes of one stage whose object the robot holds after the interaction: each
/// time put it down elsewhere ([`sample_relocation`], [`relocate_object`]), collect the stage
/// there into `c`, pick it up again. Stops at a disturbance or a failed relocation.
#[allow(clippy::too_many_arguments)]
async fn collect_relocated_scenes<R: Robot, N: StageNetworks, P: Perception, G: Rng + Send>(
    robot: &mut R,
    mut networks: Option<&mut N>,
    perception: &mut P,
    stage: &Stage,
    grasp: usize,
    c: &mut StageCollection,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<(), SelfReplayError> {
    for scene in 1..=cfg.relocations {
        let (moved, offset_mm, yaw_deg) = sample_relocation(stage, grasp, cfg, rng);
        if let Some(why) = relocate_object(robot, &moved, grasp, cfg).await? {
            sink.event(SelfReplayEvent::RelocationFailed {
                stage: stage.index,
                scene,
                why: why.clone(),
            });
            c.relocation_failed = Some(why);
            break;
        }
        sink.event(SelfReplayEvent::Relocated {
            stage: stage.index,
            scene,
            offset_mm,
            yaw_deg,
        });
        let more = collect_stage_scene(
            robot,
            networks.as_deref_mut(),
            perception,
            &moved,
            0..cfg.samples_per_stage,
            task,
            cfg,
            rng,
            sink,
        )
        .await?;
        c.absorb(more);
        if c.stopped() {
            break;
        }
        replay_stage_interaction(robot, &moved, cfg, sink).await?;
    }
    Ok(())
}

/// One stage's collection in the scene as it is: to the bottleneck, the reference image for
/// the disturbance check, then Self-Replay (or Active Self-Replay with networks).
#[allow(clippy::too_many_arguments)]
async fn collect_stage_scene<R: Robot, N: StageNetworks, P: Perception, G: Rng + Send>(
    robot: &mut R,
    networks: Option<&mut N>,
    perception: &mut P,
    stage: &Stage,
    samples: Range<usize>,
    task: &str,
    cfg: &SelfReplayConfig,
    rng: &mut G,
    sink: &mut impl SelfReplaySink,
) -> Result<StageCollection, SelfReplayError> {
    robot
        .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
        .await?;
    if cfg.theta > 0.0 {
        set_bottleneck_reference(robot, perception, stage).await?;
    }
    match networks {
        None => self_replay(robot, perception, stage, samples, task, cfg, rng, sink).await,
        Some(n) => {
            active_self_replay(robot, n, perception, stage, samples, task, cfg, rng, sink).await
        }
    }
}

/// "Go to state s_n; execute actions a_n": to the bottleneck, the demo's interaction from it.
async fn replay_stage_interaction<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    cfg: &SelfReplayConfig,
    sink: &mut impl SelfReplaySink,
) -> Result<(), SelfReplayError> {
    robot
        .move_to(stage.bottleneck, stage.gripper, cfg.move_speed)
        .await?;
    let (actions, _) = replay_interaction(robot, stage, stage.bottleneck, cfg.move_speed).await?;
    sink.event(SelfReplayEvent::InteractionReplayed {
        stage: stage.index,
        actions,
    });
    Ok(())
}

/// The interaction picks something up: the stage is reached with the gripper open and its
/// interaction ends with it closed. The index of the pose where it closes (the grasp).
pub fn picks_up(stage: &Stage) -> Option<usize> {
    let (_, last) = stage.interaction.last()?;
    if stage.gripper != Gripper::Open || *last != Gripper::Close {
        return None;
    }
    stage
        .interaction
        .iter()
        .position(|(_, g)| *g == Gripper::Close)
}

/// The stage as it is once its object has been moved by `t` (a world-frame rigid motion):
/// bottleneck, approach and interaction move with the object.
pub fn relocated(stage: &Stage, t: &Pose) -> Stage {
    Stage {
        bottleneck: t * stage.bottleneck,
        approach: stage.approach.iter().map(|p| t * p).collect(),
        interaction: stage.interaction.iter().map(|(p, g)| (t * p, *g)).collect(),
        ..stage.clone()
    }
}

/// A place to put the object down: moved within `relocation` from where the demonstration had
/// it — x, y on the table and a turn about the vertical through the grasp point. Returns the
/// stage as that scene has it, with the offset (mm) and the turn (degrees).
pub fn sample_relocation<G: Rng + ?Sized>(
    stage: &Stage,
    grasp: usize,
    cfg: &SelfReplayConfig,
    rng: &mut G,
) -> (Stage, f64, f64) {
    let (m, r) = (cfg.relocation.translation_m, cfg.relocation.rotation_rad);
    let g = stage.interaction[grasp].0.translation.vector;
    let d = Vector3::new(rng.random_range(-m..=m), rng.random_range(-m..=m), 0.0);
    let yaw = rng.random_range(-r..=r);
    let t = Translation3::from(g + d)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * Translation3::from(-g);
    (relocated(stage, &t), d.norm() * 1e3, yaw.to_degrees())
}

/// Puts the held object down where `moved` has it: carried at the interaction's end height
/// to above the new place, down the pick's retreat reversed, released at the grasp pose, and
/// back up to the new bottleneck along the pick's approach reversed. `Some(why)` when a move
/// was refused or stopped (the scene is then unknown).
pub async fn relocate_object<R: Robot>(
    robot: &mut R,
    moved: &Stage,
    grasp: usize,
    cfg: &SelfReplayConfig,
) -> Result<Option<String>, SelfReplayError> {
    let path = &moved.interaction;
    let down = path[grasp..]
        .iter()
        .rev()
        .map(|(p, _)| (*p, Gripper::Close));
    let release = std::iter::once((path[grasp].0, Gripper::Open));
    let up = path[..grasp].iter().rev().map(|(p, _)| (*p, Gripper::Open));
    for (pose, gripper) in down.chain(release).chain(up) {
        let r = match robot.move_to(pose, gripper, cfg.move_speed).await {
            Ok(r) => r,
            Err(InterfaceError::Rejected(m)) => return Ok(Some(format!("refused: {m}"))),
            Err(e) => return Err(e.into()),
        };
        if stops_interaction(r.outcome) {
            return Ok(Some(format!("{:?}", r.outcome)));
        }
    }
    Ok(None)
}

/// What the networks say about one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct StageInference {
    /// Probability of each stage (η, the stage-recognition network).
    pub stage_probabilities: Vec<f64>,
    /// The reaching action of the recognised stage's policy (π_n), relative, EE frame.
    pub action: Pose,
    /// Probability that the bottleneck has been reached (ρ_n).
    pub reached: f64,
}

impl StageInference {
    pub fn stage(&self) -> usize {
        self.stage_at_most(usize::MAX)
    }

    /// The most probable stage among `0..=furthest`.
    pub fn stage_at_most(&self, furthest: usize) -> usize {
        self.stage_probabilities
            .iter()
            .take(furthest.saturating_add(1))
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map_or(0, |(i, _)| i)
    }
}

/// The trained networks (stage recognition, per-stage reaching policy and "reached").
pub trait StageNetworks: Send {
    fn infer(
        &mut self,
        observation: &Observation,
    ) -> impl Future<Output = Result<StageInference, InterfaceError>> + Send;
}

/// How the test-time loop ended.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SolveOutcome {
    pub steps: usize,
    /// The stages whose interaction was replayed, in order.
    pub replayed: Vec<u32>,
    /// The last stage's interaction was replayed (the task is believed complete).
    pub completed: bool,
    pub aborted: Option<String>,
    /// Where each replayed interaction started (for diagnostics against the true bottleneck).
    pub interaction_starts: Vec<Pose>,
    /// The stage recognised at the last step and where the arm was then: for a run that ran out
    /// of steps, how far it got (diagnostics against the true bottleneck).
    pub last_stage: Option<u32>,
    pub final_pose: Option<Pose>,
    /// Moves to a fresh start state before a stage was tried again (`retry_from_sample`).
    pub retries: usize,
    /// The fine alignment before each replayed interaction (`fine_align`), in order.
    pub alignments: Vec<ServoOutcome>,
    /// Reaching steps per second of the time spent in them (inference + motion).
    pub loop_hz: f64,
}

/// Algorithm 3: while the task is not complete, recognise the stage, reach its bottleneck
/// with that stage's policy until the classifier says "reached" (`reached_steps` times in a
/// row), then replicate the stage's interaction. The last stage's interaction completes it.
/// `rng` draws the fresh start states of retries (`retry_from_sample`); `references` are the
/// demonstration's wrist images at the stages' bottlenecks, in stage order, for `fine_align`
/// (empty: no alignment).
pub async fn solve_task<R: Robot, N: StageNetworks, G: Rng + Send>(
    robot: &mut R,
    networks: &mut N,
    stages: &[Stage],
    references: &[ServoImage],
    cfg: &SelfReplayConfig,
    rng: &mut G,
) -> Result<SolveOutcome, SelfReplayError> {
    // Time spent in reaching steps (inference + one control period), for the loop's rate:
    // interactions and alignments are not control steps.
    let mut in_loop = std::time::Duration::ZERO;
    let mut out = SolveOutcome::default();
    let mut o = robot.observe().await?;
    let mut in_a_row = 0;
    let mut still = 0;
    let mut policy_steps = 0;
    // The stage whose interaction was replayed last, until the next stage is recognised.
    let mut just_replayed: Option<usize> = None;
    while out.steps < cfg.max_steps {
        let step_started = std::time::Instant::now();
        let inf = networks.infer(&o).await?;
        out.steps += 1;
        let furthest = if cfg.stages_in_order {
            out.replayed.iter().max().map_or(0, |&s| s as usize + 1)
        } else {
            usize::MAX
        };
        let n = inf
            .stage_at_most(furthest)
            .min(stages.len().saturating_sub(1));
        let stage = &stages[n];
        if cfg.retry_from_sample && just_replayed.is_some_and(|done| n <= done) {
            just_replayed = None;
            out.retries += 1;
            let fresh = sample_state(stage, cfg, rng);
            match robot.move_to(fresh, stage.gripper, cfg.move_speed).await {
                // A refused or blocked move: the reach goes on from wherever the arm is.
                Ok(_) | Err(InterfaceError::Rejected(_)) => {}
                Err(e) => return Err(e.into()),
            }
            o = robot.observe().await?;
            continue;
        }
        just_replayed = None;
        let inf = controller_inference(inf, &o.state.ee_pose, stage, cfg);
        tracing::debug!(
            step = out.steps,
            stage = n,
            p_reached = inf.reached,
            action_mm = inf.action.translation.vector.norm() * 1e3,
            action_deg = inf.action.rotation.angle().to_degrees(),
            "solve_task"
        );
        out.last_stage = Some(stage.index);
        out.final_pose = Some(o.state.ee_pose);
        if says_reached(&inf, cfg) {
            in_a_row += 1;
        } else {
            in_a_row = 0;
        }
        if is_identity(
            &inf.action,
            cfg.converged_action_m,
            cfg.converged_action_rad,
        ) {
            still += 1;
        } else {
            still = 0;
        }
        let converged = cfg.converged_steps > 0 && still >= cfg.converged_steps;
        if in_a_row >= cfg.reached_steps || converged {
            in_a_row = 0;
            still = 0;
            let mut here = o.state.ee_pose;
            if cfg.fine_align
                && let Some(reference) = references.get(n)
            {
                let a = level_and_align(
                    robot,
                    reference,
                    &stage.bottleneck,
                    stage.gripper,
                    &cfg.servo,
                )
                .await?;
                tracing::debug!(stage = n, ?a, "fine alignment");
                out.alignments.push(a);
                here = robot.observe().await?.state.ee_pose;
            }
            out.interaction_starts.push(here);
            let (_, stopped) = replay_interaction(robot, stage, here, cfg.move_speed).await?;
            out.replayed.push(stage.index);
            just_replayed = Some(n);
            if let Some(why) = stopped {
                out.aborted = Some(format!("stage {n} interaction: {why}"));
                break;
            }
            if n + 1 == stages.len() {
                out.completed = true;
                break;
            }
            o = robot.observe().await?;
            continue;
        }
        policy_steps += 1;
        let (r, next) = match robot
            .apply_action(inf.action, stage.gripper, cfg.control_period_s)
            .await
        {
            Ok(r) => r,
            Err(InterfaceError::Rejected(m)) => {
                out.aborted = Some(format!("action refused: {m}"));
                break;
            }
            Err(e) => return Err(e.into()),
        };
        if matches!(
            r.outcome,
            MotionOutcome::ForceLimit | MotionOutcome::WorkspaceLimit
        ) {
            out.aborted = Some(format!("{:?} while reaching stage {n}", r.outcome));
            break;
        }
        o = next;
        out.final_pose = Some(o.state.ee_pose);
        in_loop += step_started.elapsed();
    }
    out.loop_hz = policy_steps as f64 / in_loop.as_secs_f64().max(1e-9);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::interfaces::MoveResult;
    use crate::robot::{Image, RobotState, Wrench};
    use crate::testing::{block_on, pose};

    /// A kinematic arm that reaches every target exactly; its "camera" encodes the position.
    struct Arm {
        pose: Pose,
        gripper: Gripper,
        moves: Vec<Pose>,
        /// Where the gripper was commanded open after being closed (a release).
        releases: Vec<Pose>,
    }

    impl Arm {
        fn new() -> Self {
            Self {
                pose: pose(0.0, 0.0, 0.3),
                gripper: Gripper::Open,
                moves: vec![],
                releases: vec![],
            }
        }
        fn obs(&self) -> Observation {
            obs_at(self.pose, self.gripper)
        }
        fn go(&mut self, target: Pose, gripper: Gripper) -> MoveResult {
            if self.gripper == Gripper::Close && gripper == Gripper::Open {
                self.releases.push(target);
            }
            self.pose = target;
            self.gripper = gripper;
            self.moves.push(target);
            MoveResult {
                outcome: MotionOutcome::Settled,
                pose: target,
                peak_force_n: 0.0,
            }
        }
    }

    fn obs_at(p: Pose, gripper: Gripper) -> Observation {
        Observation {
            state: RobotState {
                ee_pose: p,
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

    impl Robot for Arm {
        async fn observe(&mut self) -> Result<Observation, InterfaceError> {
            Ok(self.obs())
        }
        async fn move_to(
            &mut self,
            target: Pose,
            gripper: Gripper,
            _speed: f64,
        ) -> Result<MoveResult, InterfaceError> {
            Ok(self.go(target, gripper))
        }
        async fn apply_action(
            &mut self,
            delta: Pose,
            gripper: Gripper,
            _duration_s: f64,
        ) -> Result<(MoveResult, Observation), InterfaceError> {
            let r = self.go(self.pose * delta, gripper);
            Ok((r, self.obs()))
        }
    }

    #[derive(Default)]
    struct Sink {
        episodes: Vec<Episode>,
        events: Vec<SelfReplayEvent>,
    }

    /// "DINO" over a scene that looks as it did for `undisturbed` checks, then as if knocked.
    struct Dino {
        references: usize,
        checks: usize,
        undisturbed: usize,
    }

    impl Dino {
        fn calm() -> Self {
            Self::knocked_after(usize::MAX)
        }
        fn knocked_after(undisturbed: usize) -> Self {
            Self {
                references: 0,
                checks: 0,
                undisturbed,
            }
        }
    }

    impl Perception for Dino {
        async fn set_reference(&mut self, _: &str, _: &Image) -> Result<(), InterfaceError> {
            self.references += 1;
            Ok(())
        }
        async fn similarity(
            &mut self,
            _: &str,
            _: &Image,
        ) -> Result<crate::vision::PatchSimilarity, InterfaceError> {
            self.checks += 1;
            let mean = if self.checks > self.undisturbed {
                0.5
            } else {
                1.0
            };
            Ok(crate::testing::one_patch_similarity(mean))
        }
    }

    impl SelfReplaySink for Sink {
        fn event(&mut self, event: SelfReplayEvent) {
            self.events.push(event);
        }
        fn keep(&mut self, episode: Episode) -> Result<(), SelfReplayError> {
            self.episodes.push(episode);
            Ok(())
        }
    }

    /// A pick-and-place demo: approach the cube from 12 cm, close, lift, carry to the tray,
    /// descend, open, lift. 1 cm per frame.
    fn demo() -> Vec<Observation> {
        let mut frames = vec![];
        let mut push = |p: Pose, g: Gripper| frames.push(obs_at(p, g));
        for i in 0..=10 {
            push(pose(0.0, 0.0, 0.12 - 0.01 * i as f64), Gripper::Open);
        }
        push(pose(0.0, 0.0, 0.02), Gripper::Close); // frame 11: grasp
        push(pose(0.0, 0.0, 0.02), Gripper::Close); // a pause
        for i in 1..=8 {
            push(pose(0.0, 0.0, 0.02 + 0.01 * i as f64), Gripper::Close);
        }
        for i in 1..=10 {
            push(pose(0.02 * i as f64, 0.0, 0.10), Gripper::Close);
        }
        for i in 1..=7 {
            push(pose(0.2, 0.0, 0.10 - 0.01 * i as f64), Gripper::Close);
        }
        push(pose(0.2, 0.0, 0.03), Gripper::Open); // release
        for i in 1..=6 {
            push(pose(0.2, 0.0, 0.03 + 0.01 * i as f64), Gripper::Open);
        }
        frames
    }

    #[test]
    fn stages_are_cut_at_gripper_events_with_bottlenecks_before_them() {
        let frames = demo();
        let stages = segment_demonstration(&frames, None, &SelfReplayConfig::default()).unwrap();
        assert_eq!(stages.len(), 2);
        // Stage 0: bottleneck 5 cm above the grasp (z = 0.07), interaction to 5 cm above it.
        let s0 = &stages[0];
        assert!((s0.bottleneck.translation.z - 0.07).abs() < 1e-9, "{s0:?}");
        // Its approach: from the demo's start down to the bottleneck.
        assert!((s0.approach[0].translation.z - 0.12).abs() < 1e-9);
        assert_eq!(s0.approach.last(), Some(&s0.bottleneck));
        assert_eq!(s0.gripper, Gripper::Open);
        let end0 = s0.interaction.last().unwrap().0;
        assert!((end0.translation.z - 0.07).abs() < 1e-9);
        // The pause is not in the interaction; the grasp is.
        assert_eq!(
            s0.interaction
                .iter()
                .filter(|(p, _)| (p.translation.z - 0.02).abs() < 1e-9)
                .count(),
            2
        );
        // Stage 1: carrying (gripper closed), bottleneck 5 cm above the release point; the
        // carry in free space is not part of any interaction (the policy learns it).
        let s1 = &stages[1];
        assert_eq!(s1.gripper, Gripper::Close);
        assert!((s1.bottleneck.translation.x - 0.2).abs() < 1e-9);
        assert!((s1.bottleneck.translation.z - 0.08).abs() < 1e-9, "{s1:?}");
        // Its approach starts where stage 0's interaction ended (the carry is in it).
        assert_eq!(s1.approach[0], end0);
        assert!(
            s1.approach
                .iter()
                .any(|p| (p.translation.x - 0.1).abs() < 1e-9)
        );
        assert_eq!(s1.end_frame, frames.len() - 1);
        assert!(s1.interaction.iter().any(|(_, g)| *g == Gripper::Open));
    }

    #[test]
    fn explicit_marks_set_the_bottlenecks() {
        let frames = demo();
        let cfg = SelfReplayConfig::default();
        let stages = segment_demonstration(&frames, Some(&[3, 25]), &cfg).unwrap();
        assert_eq!(stages[0].bottleneck_frame, 3);
        assert_eq!(stages[1].bottleneck_frame, 25);
        assert!(stages[0].end_frame <= 25);
        assert!(segment_demonstration(&frames, Some(&[5, 5]), &cfg).is_err());
        assert!(segment_demonstration(&frames, Some(&[500]), &cfg).is_err());
        let no_events: Vec<Observation> = frames.iter().take(8).cloned().collect();
        assert!(segment_demonstration(&no_events, None, &cfg).is_err());
    }

    #[test]
    fn sampled_states_stay_above_the_approach_less_the_allowance() {
        let frames = demo();
        let cfg = SelfReplayConfig::default();
        let stages = segment_demonstration(&frames, None, &cfg).unwrap();
        let lowest = |s: &Stage| {
            s.approach
                .iter()
                .map(|p| p.translation.vector.z)
                .fold(f64::INFINITY, f64::min)
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for stage in &stages {
            let z: Vec<f64> = (0..2000)
                .map(|_| sample_state(stage, &cfg, &mut rng).translation.vector.z)
                .collect();
            let min = z.iter().copied().fold(f64::INFINITY, f64::min);
            let max = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            assert!(min >= lowest(stage) - cfg.region_below_m - 1e-9, "{min}");
            // Still the region's full reach upward, and down to the allowance.
            assert!(min < lowest(stage) - 0.8 * cfg.region_below_m, "{min}");
            assert!(
                max > lowest(stage) + 0.8 * cfg.region.translation_m,
                "{max}"
            );
        }
        // The allowance at the region's size: the seed's symmetric region.
        let cfg = SelfReplayConfig {
            region_below_m: 1.0,
            ..cfg
        };
        let min = (0..2000)
            .map(|_| {
                sample_state(&stages[0], &cfg, &mut rng)
                    .translation
                    .vector
                    .z
            })
            .fold(f64::INFINITY, f64::min);
        assert!(min < lowest(&stages[0]) - 0.8 * cfg.region.translation_m);
    }

    #[test]
    fn the_optimal_action_is_clipped_and_straight() {
        let cfg = SelfReplayConfig::default();
        let a = compute_optimal_action(&pose(0.0, 0.0, 0.0), &pose(0.05, 0.0, 0.0), &cfg);
        assert!((a.translation.x - cfg.max_step_m).abs() < 1e-12);
        let b = compute_optimal_action(&pose(0.0, 0.0, 0.0), &pose(0.002, 0.001, 0.0), &cfg);
        assert!((b.translation.vector - Vector3::new(0.002, 0.001, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn the_height_from_the_demo_replaces_the_networks_vertical_step_only() {
        let cfg = SelfReplayConfig::default();
        // The EE is turned upside down (as a gripper looking at the table is): the action's
        // EE-frame z points down in the world.
        let flipped = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let here = Pose::from_parts(Translation3::new(0.4, 0.0, 0.05), flipped);
        let action = Pose::from_parts(
            Translation3::new(0.002, 0.0, 0.004),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.01),
        );
        let bottleneck = pose(0.5, 0.1, 0.09);
        let held = hold_bottleneck_height(&here, &action, &bottleneck, &cfg);
        let (before, after) = (here * action, here * held);
        // Up by one clipped step toward 9 cm although the network said down by 4 mm.
        assert!((after.translation.z - (0.05 + cfg.max_step_m)).abs() < 1e-12);
        assert!((after.translation.x - before.translation.x).abs() < 1e-12);
        assert!((after.translation.y - before.translation.y).abs() < 1e-12);
        assert!(after.rotation.angle_to(&before.rotation) < 1e-12);
        // At the bottleneck's height the vertical step vanishes.
        let level = Pose::from_parts(Translation3::new(0.4, 0.0, 0.09), flipped);
        let step = level * hold_bottleneck_height(&level, &action, &bottleneck, &cfg);
        assert!((step.translation.z - 0.09).abs() < 1e-12);
        // Above the bottleneck it goes down only once the horizontal motion is small.
        let high = Pose::from_parts(Translation3::new(0.4, 0.0, 0.14), flipped);
        let far = Pose::from_parts(
            Translation3::new(0.01, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        let step = high * hold_bottleneck_height(&high, &far, &bottleneck, &cfg);
        assert!((step.translation.z - 0.14).abs() < 1e-12);
        assert!((step.translation.x - 0.41).abs() < 1e-12);
        let near = Pose::from_parts(
            Translation3::new(0.003, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        let step = high * hold_bottleneck_height(&high, &near, &bottleneck, &cfg);
        assert!((step.translation.z - (0.14 - cfg.max_step_m)).abs() < 1e-12);
        let always = SelfReplayConfig {
            descend_within_m: 0.0,
            ..cfg.clone()
        };
        let step = high * hold_bottleneck_height(&high, &far, &bottleneck, &always);
        assert!((step.translation.z - (0.14 - cfg.max_step_m)).abs() < 1e-12);
    }

    /// Plain Self-Replay of every stage on the in-memory arm, the scene never disturbed.
    fn collect_in_calm_scene(
        stages: &[Stage],
        cfg: &SelfReplayConfig,
        seed: u64,
    ) -> (Vec<StageCollection>, Arm, Sink, Dino) {
        let mut arm = Arm::new();
        let mut sink = Sink::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut dino = Dino::calm();
        let out = block_on(collect_stages(
            &mut arm,
            &mut dino,
            stages,
            Resume::default(),
            "t",
            cfg,
            &mut rng,
            &mut sink,
        ))
        .unwrap();
        (out, arm, sink, dino)
    }

    #[test]
    fn self_replay_flies_back_to_each_bottleneck_and_replays_interactions() {
        let frames = demo();
        let cfg = SelfReplayConfig {
            samples_per_stage: 5,
            ..SelfReplayConfig::default()
        };
        let stages = segment_demonstration(&frames, None, &cfg).unwrap();
        let (out, arm, sink, dino) = collect_in_calm_scene(&stages, &cfg, 1);
        assert_eq!(out.len(), 2);
        // A reference per stage, a check after every flight.
        assert_eq!((dino.references, dino.checks), (2, 10));
        for (n, s) in out.iter().enumerate() {
            assert_eq!(s.trajectories, 5);
            assert_eq!(s.reached, 5, "stage {n}");
        }
        assert_eq!(sink.episodes.len(), 10);
        for e in &sink.episodes {
            let last = e.frames.last().unwrap();
            assert!(last.reached);
            // Once near enough, it stays so: the labels switch once, to true.
            let first = e.frames.iter().position(|f| f.reached).unwrap();
            assert!(e.frames[first..].iter().all(|f| f.reached));
            assert!(e.frames.iter().all(|f| f.stage == e.waypoint.unwrap()));
            // Every action moves at most one step.
            for f in &e.frames {
                let t = Vector3::new(f.action[0], f.action[1], f.action[2]).norm() as f64;
                assert!(t <= cfg.max_step_m + 1e-6);
            }
        }
        // Stage 1 is collected carrying the object.
        assert!(
            sink.episodes
                .iter()
                .filter(|e| e.waypoint == Some(1))
                .all(|e| e.frames.iter().all(|f| f.action[6] == 1.0))
        );
        // The last interaction was replayed: the arm ends where the demo ends.
        let end = frames.last().unwrap().state.ee_pose;
        assert!(pose_error(&arm.pose, &end).translation_m < 1e-9);
        assert_eq!(arm.gripper, Gripper::Open);
    }

    #[test]
    fn relocations_put_the_object_down_elsewhere_and_collect_the_stage_there_again() {
        let frames = demo();
        let cfg = SelfReplayConfig {
            samples_per_stage: 3,
            relocations: 2,
            ..SelfReplayConfig::default()
        };
        let stages = segment_demonstration(&frames, None, &cfg).unwrap();
        let grasp = picks_up(&stages[0]).expect("stage 0 picks the object up");
        assert_eq!(picks_up(&stages[1]), None, "stage 1 releases it");
        let (out, arm, sink, dino) = collect_in_calm_scene(&stages, &cfg, 3);
        // Stage 0 in the demo's scene and two more; stage 1 (a release) once.
        assert_eq!((out[0].relocated_scenes, out[0].trajectories), (2, 9));
        assert_eq!((out[1].relocated_scenes, out[1].trajectories), (0, 3));
        assert_eq!(dino.references, 4, "a reference image per scene");
        // Each release put the object down at the grasp's height, moved within the range.
        let demo_grasp = stages[0].interaction[grasp].0;
        assert_eq!(arm.releases.len(), 3, "two relocations and the final place");
        for r in &arm.releases[..2] {
            assert!((r.translation.z - demo_grasp.translation.z).abs() < 1e-9);
            let d = (r.translation.vector - demo_grasp.translation.vector).norm();
            assert!(d > 1e-4 && d <= cfg.relocation.translation_m * 2f64.sqrt() + 1e-9);
        }
        // The stage-0 flights of each scene end on that scene's bottleneck: three of them, all
        // at the demo's bottleneck height.
        let mut ends: Vec<Pose> = vec![];
        for e in sink.episodes.iter().filter(|e| e.waypoint == Some(0)) {
            let end = e.frames.last().unwrap();
            assert!(end.reached);
            let p = pose(
                f64::from(end.ee_pose[0]),
                f64::from(end.ee_pose[1]),
                f64::from(end.ee_pose[2]),
            );
            if !ends
                .iter()
                .any(|q| (q.translation.vector - p.translation.vector).norm() < 0.004)
            {
                ends.push(p);
            }
        }
        assert_eq!(ends.len(), 3, "{ends:?}");
        let height = stages[0].bottleneck.translation.z;
        assert!(
            ends.iter()
                .all(|p| (p.translation.z - height).abs() < 0.004)
        );
        let relocated = sink
            .events
            .iter()
            .filter(|e| matches!(e, SelfReplayEvent::Relocated { stage: 0, .. }))
            .count();
        assert_eq!(relocated, 2);
        // The task still ends as the demo does.
        let end = frames.last().unwrap().state.ee_pose;
        assert!(pose_error(&arm.pose, &end).translation_m < 1e-9);
    }

    /// Networks that know the truth: the stage from the gripper, the action toward the
    /// bottleneck, "reached" from the distance. Solving must then replay both interactions.
    struct Oracle {
        stages: Vec<Stage>,
        cfg: SelfReplayConfig,
    }

    impl StageNetworks for Oracle {
        async fn infer(&mut self, o: &Observation) -> Result<StageInference, InterfaceError> {
            let n = usize::from(o.state.gripper == Gripper::Close);
            let b = &self.stages[n].bottleneck;
            let p = &o.state.ee_pose;
            let mut probs = vec![0.0; self.stages.len()];
            probs[n] = 1.0;
            Ok(StageInference {
                stage_probabilities: probs,
                action: compute_optimal_action(p, b, &self.cfg),
                reached: f64::from(u8::from(bottleneck_reached(p, b, &self.cfg))),
            })
        }
    }

    #[test]
    fn active_self_replay_records_where_the_networks_go_and_corrects_their_failures() {
        let frames = demo();
        let cfg = SelfReplayConfig {
            samples_per_stage: 3,
            ..SelfReplayConfig::default()
        };
        let stages = segment_demonstration(&frames, None, &cfg).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        // Perfect networks: every flight is theirs and ends at the bottleneck.
        let mut arm = Arm::new();
        let mut sink = Sink::default();
        let mut oracle = Oracle {
            stages: stages.clone(),
            cfg: cfg.clone(),
        };
        let out = block_on(collect_stages_active(
            &mut arm,
            &mut oracle,
            &mut Dino::calm(),
            &stages,
            Resume::default(),
            "t",
            &cfg,
            &mut rng,
            &mut sink,
        ))
        .unwrap();
        assert!(out.iter().all(|s| s.network_reached == 3 && s.reached == 3));
        // Networks that stand still and say "reached" at once: each sample is a false
        // "reached", corrected by the optimal flight from where they stopped.
        struct Liar;
        impl StageNetworks for Liar {
            async fn infer(&mut self, _: &Observation) -> Result<StageInference, InterfaceError> {
                Ok(StageInference {
                    stage_probabilities: vec![1.0, 0.0],
                    action: Pose::identity(),
                    reached: 1.0,
                })
            }
        }
        let mut sink = Sink::default();
        let out = block_on(collect_stages_active(
            &mut arm,
            &mut Liar,
            &mut Dino::calm(),
            &stages,
            Resume::default(),
            "t",
            &cfg,
            &mut rng,
            &mut sink,
        ))
        .unwrap();
        assert!(out.iter().all(|s| s.network_false_reached == 3), "{out:?}");
        assert!(
            sink.episodes
                .iter()
                .all(|e| e.frames.last().unwrap().reached)
        );
    }

    #[test]
    fn the_active_drive_stays_above_the_sampling_floor() {
        let frames = demo();
        let stages = segment_demonstration(&frames, None, &SelfReplayConfig::default()).unwrap();
        // Networks that dive 1 cm per step (in the world) and never say "reached".
        struct Diver;
        impl StageNetworks for Diver {
            async fn infer(&mut self, o: &Observation) -> Result<StageInference, InterfaceError> {
                let p = o.state.ee_pose;
                let mut down = p;
                down.translation.z -= 0.01;
                Ok(StageInference {
                    stage_probabilities: vec![1.0, 0.0],
                    action: relative_pose(&p, &down),
                    reached: 0.0,
                })
            }
        }
        let lowest_drive = |active_floor: bool| {
            let cfg = SelfReplayConfig {
                active_floor,
                max_return_steps: 10,
                ..SelfReplayConfig::default()
            };
            let mut arm = Arm::new();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
            let out = block_on(active_self_replay(
                &mut arm,
                &mut Diver,
                &mut Dino::calm(),
                &stages[0],
                0..3,
                "t",
                &cfg,
                &mut rng,
                &mut Sink::default(),
            ))
            .unwrap();
            assert_eq!(out.network_lost, 3, "{out:?}");
            let z = arm.moves.iter().map(|p| p.translation.z);
            (
                z.fold(f64::INFINITY, f64::min),
                sampling_floor(&stages[0], &cfg),
            )
        };
        let (lowest, floor) = lowest_drive(true);
        assert!((lowest - floor).abs() < 1e-9, "{lowest} vs floor {floor}");
        let (lowest, floor) = lowest_drive(false);
        assert!(lowest < floor - 0.02, "{lowest} vs floor {floor}");
        // Below the floor already: no jump up, the horizontal step and the turn kept.
        let at = pose(0.1, 0.2, 0.05);
        let step = relative_pose(
            &at,
            &Pose::from_parts(
                nalgebra::Translation3::new(0.105, 0.2, 0.03),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.02) * at.rotation,
            ),
        );
        let to = apply_relative(&at, &keep_above(&at, &step, 0.1));
        assert!(
            (to.translation.z - 0.05).abs() < 1e-12 && (to.translation.x - 0.105).abs() < 1e-12
        );
        assert!((to.rotation.angle_to(&at.rotation) - 0.02).abs() < 1e-9);
    }

    #[test]
    fn a_disturbed_scene_drops_that_flight_and_stops_the_round_until_a_reset() {
        let frames = demo();
        let cfg = SelfReplayConfig {
            samples_per_stage: 5,
            ..SelfReplayConfig::default()
        };
        let stages = segment_demonstration(&frames, None, &cfg).unwrap();
        let mut arm = Arm::new();
        let mut sink = Sink::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // The third flight of stage 0 knocks the object.
        let mut dino = Dino::knocked_after(2);
        let out = block_on(collect_stages(
            &mut arm,
            &mut dino,
            &stages,
            Resume::default(),
            "t",
            &cfg,
            &mut rng,
            &mut sink,
        ))
        .unwrap();
        assert_eq!(out.len(), 1, "no stage after the disturbance: {out:?}");
        assert_eq!(out[0].trajectories, 2);
        assert_eq!(out[0].disturbed, Some((2, 0.5)));
        let out_before_reset = out[0].clone();
        assert_eq!(sink.episodes.len(), 2);
        assert!(sink.events.iter().any(|e| matches!(
            e,
            SelfReplayEvent::Disturbed {
                stage: 0,
                sample: 2,
                ..
            }
        )));
        // Its interaction is not replayed from a scene the demonstration never showed.
        assert!(
            !sink
                .events
                .iter()
                .any(|e| matches!(e, SelfReplayEvent::InteractionReplayed { .. }))
        );
        // After a reset, collection goes on from the next stage: stage 0's interaction is
        // replayed to get there, only stage 1 is collected.
        let mut arm = Arm::new();
        let mut sink = Sink::default();
        let out = block_on(collect_stages(
            &mut arm,
            &mut Dino::calm(),
            &stages,
            Resume::at_stage(1),
            "t",
            &cfg,
            &mut rng,
            &mut sink,
        ))
        .unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].trajectories, 5);
        assert!(sink.episodes.iter().all(|e| e.waypoint == Some(1)));
        assert!(
            sink.episodes
                .iter()
                .all(|e| e.frames.iter().all(|f| f.action[6] == 1.0)),
            "stage 1 is collected carrying the object"
        );
        // Or from the stopped stage's next sample: stage 0 draws samples 3 and 4 only (the
        // rest of its K = 5), replays its interaction, and stage 1 is collected in full.
        let mut sink = Sink::default();
        let mut rest = block_on(collect_stages(
            &mut Arm::new(),
            &mut Dino::calm(),
            &stages,
            Resume {
                stage: 0,
                sample: 3,
            },
            "t",
            &cfg,
            &mut rng,
            &mut sink,
        ))
        .unwrap();
        assert_eq!(rest.len(), 2);
        assert_eq!((rest[0].trajectories, rest[1].trajectories), (2, 5));
        let samples: Vec<usize> = sink
            .events
            .iter()
            .filter_map(|e| match e {
                SelfReplayEvent::Trajectory {
                    stage: 0, sample, ..
                } => Some(*sample),
                _ => None,
            })
            .collect();
        assert_eq!(samples, vec![3, 4]);
        let mut stage0 = out_before_reset.clone();
        stage0.resumed_with(rest.remove(0));
        assert_eq!(stage0.trajectories, 4);
        assert!(
            !stage0.stopped(),
            "the stage went on to its end: {stage0:?}"
        );
        assert_eq!(stage0.resumed, 1);
        // θ = 0: no check at all.
        let cfg = SelfReplayConfig { theta: 0.0, ..cfg };
        let mut dino = Dino::knocked_after(0);
        let out = block_on(collect_stages(
            &mut Arm::new(),
            &mut dino,
            &stages,
            Resume::default(),
            "t",
            &cfg,
            &mut rng,
            &mut Sink::default(),
        ))
        .unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!((dino.references, dino.checks), (0, 0));
    }

    /// The oracle's action, but a stage head that always favours the last stage a little.
    fn rng() -> rand_chacha::ChaCha8Rng {
        rand_chacha::ChaCha8Rng::seed_from_u64(0)
    }

    /// An oracle whose stage head never sees the grasp: after every stage-0 interaction it
    /// says stage 0 again, as after a missed grasp.
    struct NeverHolds(Oracle);

    impl StageNetworks for NeverHolds {
        async fn infer(&mut self, o: &Observation) -> Result<StageInference, InterfaceError> {
            let mut open = o.clone();
            open.state.gripper = Gripper::Open;
            self.0.infer(&open).await
        }
    }

    #[test]
    fn a_stage_recognised_again_is_retried_from_a_fresh_start_state() {
        let frames = demo();
        let cfg = SelfReplayConfig {
            max_steps: 200,
            ..SelfReplayConfig::default()
        };
        let stages = segment_demonstration(&frames, None, &cfg).unwrap();
        let run = |retry_from_sample: bool| {
            let cfg = SelfReplayConfig {
                retry_from_sample,
                ..cfg.clone()
            };
            let mut nets = NeverHolds(Oracle {
                stages: stages.clone(),
                cfg: cfg.clone(),
            });
            let mut arm = Arm::new();
            let out = block_on(solve_task(
                &mut arm,
                &mut nets,
                &stages,
                &[],
                &cfg,
                &mut rng(),
            ))
            .unwrap();
            (out, arm.moves)
        };
        let (out, _) = run(false);
        assert!(
            out.replayed.len() >= 2 && out.replayed.iter().all(|&s| s == 0),
            "{out:?}"
        );
        assert_eq!(out.retries, 0);
        let (out, moves) = run(true);
        assert!(
            out.replayed.len() >= 2 && out.replayed.iter().all(|&s| s == 0),
            "{out:?}"
        );
        // A fresh start before every attempt after the first, drawn by the stage's sampling:
        // the first retry goes where the first draw of the same generator lies.
        assert!(out.retries + 1 >= out.replayed.len() && out.retries <= out.replayed.len());
        let first = sample_state(&stages[0], &cfg, &mut rng());
        assert!(
            moves
                .iter()
                .any(|p| pose_error(p, &first).translation_m < 1e-12)
        );
    }

    struct SkipsAhead(Oracle);

    impl StageNetworks for SkipsAhead {
        async fn infer(&mut self, o: &Observation) -> Result<StageInference, InterfaceError> {
            let mut inf = self.0.infer(o).await?;
            let k = inf.stage_probabilities.len();
            inf.stage_probabilities = vec![0.4 / (k - 1) as f64; k];
            inf.stage_probabilities[k - 1] = 0.6;
            Ok(inf)
        }
    }

    #[test]
    fn the_recognised_stage_never_runs_ahead_of_the_interactions_replayed() {
        let frames = demo();
        let cfg = SelfReplayConfig::default();
        let stages = segment_demonstration(&frames, None, &cfg).unwrap();
        let oracle = || {
            SkipsAhead(Oracle {
                stages: stages.clone(),
                cfg: cfg.clone(),
            })
        };
        let out = block_on(solve_task(
            &mut Arm::new(),
            &mut oracle(),
            &stages,
            &[],
            &cfg,
            &mut rng(),
        ))
        .unwrap();
        assert_eq!(out.replayed, vec![0, 1], "{out:?}");
        // The seed's plain argmax goes straight to the last stage's interaction.
        let plain = SelfReplayConfig {
            stages_in_order: false,
            ..cfg.clone()
        };
        let out = block_on(solve_task(
            &mut Arm::new(),
            &mut oracle(),
            &stages,
            &[],
            &plain,
            &mut rng(),
        ))
        .unwrap();
        assert_eq!(out.replayed, vec![1], "{out:?}");
    }

    #[test]
    fn levelling_takes_the_bottlenecks_height_and_tilt_and_keeps_position_and_turn() {
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let bottleneck = Pose::from_parts(Translation3::new(0.5, 0.0, 0.1), down);
        let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.2);
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.05);
        let current = Pose::from_parts(Translation3::new(0.51, 0.02, 0.13), down * turn * tilt);
        let level = crate::servo::level_to(&current, &bottleneck);
        assert!((level.translation.vector - Vector3::new(0.51, 0.02, 0.1)).norm() < 1e-12);
        // Its tool axis is the bottleneck's; the turn about it is the current one.
        let axis = |p: &Pose| p.rotation * Vector3::z();
        assert!((axis(&level) - axis(&bottleneck)).norm() < 1e-9);
        let rel = bottleneck.rotation.inverse() * level.rotation;
        assert!((rel.angle() - 0.2).abs() < 2e-3, "{}", rel.angle());
    }

    #[test]
    fn solving_reaches_each_bottleneck_then_replays_its_interaction() {
        let frames = demo();
        let cfg = SelfReplayConfig::default();
        let stages = segment_demonstration(&frames, None, &cfg).unwrap();
        let mut arm = Arm::new();
        arm.pose = pose(0.03, -0.02, 0.1);
        let mut nets = Oracle {
            stages: stages.clone(),
            cfg: cfg.clone(),
        };
        let out = block_on(solve_task(
            &mut arm,
            &mut nets,
            &stages,
            &[],
            &cfg,
            &mut rng(),
        ))
        .unwrap();
        assert!(out.completed, "{out:?}");
        assert_eq!(out.replayed, vec![0, 1]);
        assert!(out.aborted.is_none());
        for (start, stage) in out.interaction_starts.iter().zip(&stages) {
            assert!(bottleneck_reached(start, &stage.bottleneck, &cfg));
        }
        // A network that never says "reached" runs out of steps without replaying anything.
        struct Never;
        impl StageNetworks for Never {
            async fn infer(&mut self, _: &Observation) -> Result<StageInference, InterfaceError> {
                Ok(StageInference {
                    stage_probabilities: vec![1.0, 0.0],
                    action: Pose::identity(),
                    reached: 0.0,
                })
            }
        }
        let cfg2 = SelfReplayConfig {
            max_steps: 20,
            converged_steps: 0,
            height_from_demo: false,
            ..cfg.clone()
        };
        let out = block_on(solve_task(
            &mut arm,
            &mut Never,
            &stages,
            &[],
            &cfg2,
            &mut rng(),
        ))
        .unwrap();
        assert!(!out.completed);
        assert_eq!(out.steps, 20);
        assert!(out.replayed.is_empty());
        // With the convergence rule, a policy at rest for `converged_steps` starts the
        // interaction where it rests although the classifier never agrees.
        let cfg3 = SelfReplayConfig {
            max_steps: 20,
            converged_steps: 15,
            height_from_demo: false,
            ..cfg
        };
        let resting = arm.pose;
        let out = block_on(solve_task(
            &mut arm,
            &mut Never,
            &stages,
            &[],
            &cfg3,
            &mut rng(),
        ))
        .unwrap();
        assert_eq!(out.replayed.first(), Some(&0), "{out:?}");
        assert_eq!(out.interaction_starts[0], resting);
    }
}

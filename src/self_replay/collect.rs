//! Self-Replay Algorithm 1 for one stage: sample a state, fly back to the bottleneck with the
//! optimal action, record every step with its stage and "reached" labels, and check the scene
//! (MILES' disturbance check) once back.

use std::ops::Range;

use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;

use super::{
    Collector, SelfReplayConfig, SelfReplayError, SelfReplayEvent, SelfReplaySink, Stage,
    StageCollection, stages::stops_interaction,
};
use crate::action::action_from_pose;
use crate::dataset::{Episode, EpisodeKind, Frame};
use crate::interfaces::{InterfaceError, MotionOutcome, MoveResult, Perception, Robot};
use crate::robot::{Gripper, ImageEncoding, Observation};
use crate::se3::{Pose, interpolate, pose_error, relative_pose, sample_pose_within};

/// "Sample a state in the robot workspace": a pose within the region around a random pose of
/// the stage's approach — so the data covers wherever the previous stage (or the start) leaves
/// the arm, not only the bottleneck's neighbourhood.
pub fn sample_state<R: Rng + ?Sized>(stage: &Stage, cfg: &SelfReplayConfig, rng: &mut R) -> Pose {
    let around = if stage.approach.is_empty() {
        stage.bottleneck
    } else {
        stage.approach[rng.random_range(0..stage.approach.len())]
    };
    let mut p = sample_pose_within(&around, &cfg.sampling.region, rng);
    let below = cfg
        .sampling
        .region_below_m
        .min(cfg.sampling.region.translation_m);
    if below < cfg.sampling.region.translation_m {
        p.translation.vector.z = around.translation.vector.z
            + rng.random_range(-below..=cfg.sampling.region.translation_m);
    }
    if cfg.sampling.yaw_rad > 0.0 {
        let yaw = rng.random_range(-cfg.sampling.yaw_rad..=cfg.sampling.yaw_rad);
        p.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * p.rotation;
    }
    p
}

/// "Compute the optimal action as s_bottleneck − s_t": the relative transform to the
/// bottleneck, clipped to one control step (the same fraction of translation and rotation, so
/// the flight is straight).
pub fn compute_optimal_action(current: &Pose, bottleneck: &Pose, cfg: &SelfReplayConfig) -> Pose {
    let full = relative_pose(current, bottleneck);
    let t = full.translation.vector.norm();
    let r = full.rotation.angle();
    let scale = (cfg.flight.max_step_m / t.max(1e-12))
        .min(cfg.flight.max_step_rad / r.max(1e-12))
        .min(1.0);
    interpolate(&Pose::identity(), &full, scale)
}

/// True when the flight has arrived at the bottleneck.
pub fn arrived(current: &Pose, bottleneck: &Pose, cfg: &SelfReplayConfig) -> bool {
    let e = pose_error(current, bottleneck);
    e.translation_m <= cfg.flight.arrive_m && e.rotation_rad <= cfg.flight.arrive_rad
}

/// True when `current` is near enough the bottleneck to start the interaction (the "reached"
/// label).
pub fn bottleneck_reached(current: &Pose, bottleneck: &Pose, cfg: &SelfReplayConfig) -> bool {
    let e = pose_error(current, bottleneck);
    e.translation_m <= cfg.flight.reached_m && e.rotation_rad <= cfg.flight.reached_rad
}

/// One labelled frame of Self-Replay data.
pub(super) fn frame(
    o: &Observation,
    action: &Pose,
    gripper: Gripper,
    stage: u32,
    reached: bool,
) -> Frame {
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

/// The return flight: from the observation `o`, the optimal action toward the bottleneck until
/// it is reached (or `max_return_steps`), every step recorded. True when it got there.
pub(super) async fn fly_back<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    cfg: &SelfReplayConfig,
    mut o: Observation,
    frames: &mut Vec<Frame>,
) -> Result<bool, SelfReplayError> {
    for _ in 0..cfg.flight.max_return_steps {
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
pub(super) async fn control_step<R: Robot>(
    robot: &mut R,
    action: Pose,
    gripper: Gripper,
    cfg: &SelfReplayConfig,
) -> Result<Option<Observation>, SelfReplayError> {
    match robot
        .apply_action(action, gripper, cfg.flight.control_period_s)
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

/// The perception reference for a stage's scene: the wrist image at its bottleneck when the
/// stage's collection starts.
pub fn reference_id(stage: &Stage) -> String {
    format!("self-replay-bottleneck-{}", stage.index)
}

/// How closely the demonstration's approach is followed on the way to a bottleneck.
pub const APPROACH_TOLERANCE_M: f64 = 0.005;

/// The arm counts as at the bottleneck for its reference image within this distance and
/// angle: looser than any settle tolerance, far tighter than a move that met an obstacle
/// (robosuite's PickPlaceCan: 124–404 mm short, the can against a bin wall).
pub const AT_BOTTLENECK_M: f64 = 0.01;
pub const AT_BOTTLENECK_RAD: f64 = 0.0873; // 5°

/// "Go to state s_n" the way the demonstration went: from the approach's corner nearest the
/// arm, through the corners that follow, to the bottleneck ([`Stage::approach_corners`]). A
/// straight line from where the previous stage ended can cut through what the demonstration
/// went around — on PickPlaceCan the carried can meets the bin walls. Stops at the first move
/// that ends on a safety limit; returns the last move's result.
pub async fn go_to_bottleneck<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    speed: f64,
) -> Result<MoveResult, SelfReplayError> {
    let here = robot.observe().await?.state.ee_pose;
    let corners = stage.approach_corners(APPROACH_TOLERANCE_M);
    let join = (0..corners.len())
        .min_by(|&i, &j| {
            let d = |k: usize| pose_error(&here, &corners[k]).translation_m;
            d(i).total_cmp(&d(j))
        })
        .unwrap_or(0);
    let mut last = None;
    for p in &corners[join..] {
        let m = robot.move_to(*p, stage.gripper, speed).await?;
        let blocked = stops_interaction(m.outcome);
        last = Some(m);
        if blocked {
            break;
        }
    }
    match last {
        Some(m) => Ok(m),
        None => Ok(robot
            .move_to(stage.bottleneck, stage.gripper, speed)
            .await?),
    }
}

/// Why the arm is not at the stage's bottleneck after `arrival` (None when it is).
pub fn missed_bottleneck(stage: &Stage, arrival: &MoveResult) -> Option<String> {
    let e = pose_error(&arrival.pose, &stage.bottleneck);
    (e.translation_m > AT_BOTTLENECK_M || e.rotation_rad > AT_BOTTLENECK_RAD).then(|| {
        format!(
            "the move to stage {}'s bottleneck ended {:?} {:.0} mm / {:.1}° from it (peak force {:.1} N)",
            stage.index,
            arrival.outcome,
            e.translation_m * 1e3,
            e.rotation_rad.to_degrees(),
            arrival.peak_force_n
        )
    })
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
        .move_to(stage.bottleneck, stage.gripper, cfg.flight.move_speed)
        .await?;
    let o = robot.observe().await?;
    let mut sim = perception
        .similarity(&reference_id(stage), &o.wrist_rgb)
        .await
        .map_err(SelfReplayError::Perception)?;
    sim.threshold = cfg.theta;
    Ok((sim.disturbed(), sim.mean))
}

/// A recorded flight: its frames, whether it reached the bottleneck, the image size.
struct Flight {
    frames: Vec<Frame>,
    reached: bool,
    size: (u32, u32),
}

fn image_size(o: &Observation) -> Result<(u32, u32), SelfReplayError> {
    if o.wrist_rgb.encoding != ImageEncoding::Rgb8 {
        return Err(SelfReplayError::Invalid(
            "Self-Replay records RGB8 wrist images".into(),
        ));
    }
    Ok((o.wrist_rgb.width, o.wrist_rgb.height))
}

impl<R: Robot, P: Perception, G: Rng + Send, S: SelfReplaySink> Collector<'_, R, P, G, S> {
    /// The start of one flight: a sampled state, the arm there and what it sees (RGB8, with its
    /// size) — or `None` when the arm refused the state (it is then back at the bottleneck).
    pub(super) async fn start_flight(
        &mut self,
        stage: &Stage,
        sample: usize,
        out: &mut StageCollection,
    ) -> Result<Option<(Observation, (u32, u32))>, SelfReplayError> {
        let s_r = sample_state(stage, self.cfg, self.rng);
        if !self.go_to_sample(stage, s_r, sample, out).await? {
            return Ok(None);
        }
        let o = self.robot.observe().await?;
        let size = image_size(&o)?;
        Ok(Some((o, size)))
    }

    /// Moves to a sampled state; false (and back to the bottleneck) when the arm refuses.
    async fn go_to_sample(
        &mut self,
        stage: &Stage,
        s_r: Pose,
        sample: usize,
        out: &mut StageCollection,
    ) -> Result<bool, SelfReplayError> {
        let speed = self.cfg.flight.move_speed;
        // A state outside the arm's workspace (below the table, say) is refused like one the arm
        // cannot reach.
        let outcome = match self.robot.move_to(s_r, stage.gripper, speed).await {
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
        self.sink.event(SelfReplayEvent::SampleRefused {
            stage: stage.index,
            sample,
            outcome,
        });
        self.robot
            .move_to(stage.bottleneck, stage.gripper, speed)
            .await?;
        Ok(false)
    }

    /// The end of one flight: the optimal return from `o` to the bottleneck (its steps
    /// appended to `frames`), the disturbance check there (when `theta` > 0), and, if the scene
    /// is as it was, the trajectory to the sink. False when the scene was disturbed (the flight
    /// is dropped and the stage stops).
    pub(super) async fn finish_flight(
        &mut self,
        stage: &Stage,
        sample: usize,
        (o, size): (Observation, (u32, u32)),
        mut frames: Vec<Frame>,
        out: &mut StageCollection,
    ) -> Result<bool, SelfReplayError> {
        let reached = fly_back(self.robot, stage, self.cfg, o, &mut frames).await?;
        if self.disturbed_after(stage, sample, out).await? {
            return Ok(false);
        }
        let flight = Flight {
            frames,
            reached,
            size,
        };
        self.keep_trajectory(stage, sample, flight, out).await?;
        Ok(true)
    }

    /// The check after a flight (when `theta` > 0); on a disturbance records it and says stop.
    async fn disturbed_after(
        &mut self,
        stage: &Stage,
        sample: usize,
        out: &mut StageCollection,
    ) -> Result<bool, SelfReplayError> {
        if self.cfg.theta <= 0.0 {
            return Ok(false);
        }
        let (disturbed, similarity) =
            check_env_disturbance(self.robot, self.perception, stage, self.cfg).await?;
        if disturbed {
            out.disturbed = Some((sample, similarity));
            self.sink.event(SelfReplayEvent::Disturbed {
                stage: stage.index,
                sample,
                similarity,
            });
        }
        Ok(disturbed)
    }

    /// Hands a recorded trajectory to the sink, and gets the arm to the bottleneck if the flight
    /// did not.
    async fn keep_trajectory(
        &mut self,
        stage: &Stage,
        sample: usize,
        flight: Flight,
        out: &mut StageCollection,
    ) -> Result<(), SelfReplayError> {
        let Flight {
            frames,
            reached,
            size,
        } = flight;
        out.trajectories += 1;
        out.reached += usize::from(reached);
        out.frames += frames.len();
        self.sink.event(SelfReplayEvent::Trajectory {
            stage: stage.index,
            sample,
            frames: frames.len(),
            reached,
        });
        self.sink.keep(Episode {
            index: 0,
            kind: EpisodeKind::SelfReplay,
            task: self.task.into(),
            waypoint: Some(stage.index),
            width: size.0,
            height: size.1,
            fps: (1.0 / self.cfg.flight.control_period_s) as f32,
            frames,
        })?;
        if !reached {
            self.robot
                .move_to(stage.bottleneck, stage.gripper, self.cfg.flight.move_speed)
                .await?;
        }
        Ok(())
    }

    /// Self-Replay Algorithm 1 for one stage: for each of the `samples` (K in all, the rest of
    /// them for a stage resumed after a reset), move to a random state around the stage's
    /// approach, then fly back to the bottleneck with the optimal action, recording (o_t, a_t)
    /// with the stage and "reached" labels. The arm ends at the bottleneck.
    pub async fn self_replay(
        &mut self,
        stage: &Stage,
        samples: Range<usize>,
    ) -> Result<StageCollection, SelfReplayError> {
        let mut out = StageCollection::default();
        for sample in samples {
            let Some((o, size)) = self.start_flight(stage, sample, &mut out).await? else {
                continue;
            };
            if !self
                .finish_flight(stage, sample, (o, size), vec![], &mut out)
                .await?
            {
                break;
            }
        }
        Ok(out)
    }
}

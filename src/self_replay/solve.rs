//! Self-Replay Algorithm 3, the test-time loop: recognise the stage, reach its bottleneck with
//! the networks until they say "reached", align, replay the stage's interaction.

use std::future::Future;

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{SelfReplayConfig, SelfReplayError, Stage, replay_interaction, sample_state};
use crate::interfaces::{InterfaceError, MotionOutcome, Robot};
use crate::robot::Observation;
use crate::se3::{Pose, apply_relative, is_identity, relative_pose};
use crate::servo::{ServoOutcome, level_and_align};
use crate::vision::ServoImage;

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
    if dz < 0.0 && cfg.test_time.descend_within_m > 0.0 && across > cfg.test_time.descend_within_m {
        dz = 0.0;
    }
    target.translation.z =
        current.translation.z + dz.clamp(-cfg.flight.max_step_m, cfg.flight.max_step_m);
    relative_pose(current, &target)
}

/// The test-time controller's reading of the networks at pose `at`: their inference, with the
/// height taken from the demo when `height_from_demo` is on. (Active Self-Replay drives with
/// the networks' own action, where the data is to be collected.)
pub fn controller_inference(
    mut inf: StageInference,
    at: &Pose,
    stage: &Stage,
    cfg: &SelfReplayConfig,
) -> StageInference {
    if cfg.test_time.height_from_demo {
        inf.action = hold_bottleneck_height(at, &inf.action, &stage.bottleneck, cfg);
    }
    inf
}

/// The networks' verdict "bottleneck reached": the classifier says so and the reaching policy
/// agrees (its action is nearly still — the optimal action shrinks only near the bottleneck).
pub fn says_reached(inf: &StageInference, cfg: &SelfReplayConfig) -> bool {
    inf.reached >= cfg.test_time.reached_probability
        && inf.action.translation.vector.norm() <= cfg.test_time.reached_max_action_m
        && inf.action.rotation.angle() <= cfg.test_time.reached_max_action_rad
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

/// Self-Replay Algorithm 3: while the task is not complete, recognise the stage, reach its
/// bottleneck with that stage's policy until the classifier says "reached" (`reached_steps`
/// times in a row), then replicate the stage's interaction. The last stage's interaction
/// completes it. `rng` draws the fresh start states of retries (`retry_from_sample`);
/// `references` are the demonstration's wrist images at the stages' bottlenecks, in stage
/// order, for `fine_align` (empty: no alignment).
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
    let mut verdict = ReachedVerdict::default();
    let mut policy_steps = 0;
    // The stage whose interaction was replayed last, until the next stage is recognised.
    let mut just_replayed: Option<usize> = None;
    while out.steps < cfg.test_time.max_steps {
        let step_started = std::time::Instant::now();
        let inf = networks.infer(&o).await?;
        out.steps += 1;
        let n = recognise_stage(&inf, &out.replayed, stages.len(), cfg);
        let stage = &stages[n];
        if cfg.test_time.retry_from_sample && just_replayed.take().is_some_and(|done| n <= done) {
            out.retries += 1;
            o = retry_from_fresh_state(robot, stage, cfg, rng).await?;
            continue;
        }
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
        if verdict.reached(&inf, cfg) {
            let here = o.state.ee_pose;
            let reference = references.get(n);
            let stopped = align_and_replay(robot, stage, here, reference, cfg, &mut out).await?;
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
        match reach_step(robot, &inf.action, stage, cfg).await? {
            Ok(next) => o = next,
            Err(why) => {
                out.aborted = Some(why);
                break;
            }
        }
        out.final_pose = Some(o.state.ee_pose);
        in_loop += step_started.elapsed();
    }
    out.loop_hz = policy_steps as f64 / in_loop.as_secs_f64().max(1e-9);
    Ok(out)
}

/// The stage the networks recognise: the stage head's argmax, with `stages_in_order` among
/// the stages up to one past the furthest interaction replayed.
fn recognise_stage(
    inf: &StageInference,
    replayed: &[u32],
    stages: usize,
    cfg: &SelfReplayConfig,
) -> usize {
    let furthest = if cfg.test_time.stages_in_order {
        replayed.iter().max().map_or(0, |&s| s as usize + 1)
    } else {
        usize::MAX
    };
    inf.stage_at_most(furthest).min(stages.saturating_sub(1))
}

/// `retry_from_sample`: the arm moves to a fresh random state of the stage's region and the
/// reach starts again from there (a refused or blocked move: from wherever the arm is).
async fn retry_from_fresh_state<R: Robot, G: Rng + Send>(
    robot: &mut R,
    stage: &Stage,
    cfg: &SelfReplayConfig,
    rng: &mut G,
) -> Result<Observation, SelfReplayError> {
    let fresh = sample_state(stage, cfg, rng);
    match robot
        .move_to(fresh, stage.gripper, cfg.flight.move_speed)
        .await
    {
        Ok(_) | Err(InterfaceError::Rejected(_)) => {}
        Err(e) => return Err(e.into()),
    }
    Ok(robot.observe().await?)
}

/// When the reach is over: `reached_steps` "reached" verdicts in a row ([`says_reached`]), or
/// the policy at rest for `converged_steps` (MILES' stop rule).
#[derive(Debug, Default)]
struct ReachedVerdict {
    in_a_row: usize,
    still: usize,
}

impl ReachedVerdict {
    /// Counts this step's inference; true (and the counts start over) when the reach is over.
    fn reached(&mut self, inf: &StageInference, cfg: &SelfReplayConfig) -> bool {
        self.in_a_row = if says_reached(inf, cfg) {
            self.in_a_row + 1
        } else {
            0
        };
        let at_rest = is_identity(
            &inf.action,
            cfg.test_time.converged_action_m,
            cfg.test_time.converged_action_rad,
        );
        self.still = if at_rest { self.still + 1 } else { 0 };
        let converged =
            cfg.test_time.converged_steps > 0 && self.still >= cfg.test_time.converged_steps;
        if self.in_a_row >= cfg.test_time.reached_steps || converged {
            *self = Self::default();
            return true;
        }
        false
    }
}

/// At a reached bottleneck (the hand `here`): the fine alignment onto the demonstration's
/// image there (with `fine_align` and a `reference`), then the stage's interaction replayed
/// from where the hand is. Records both in `out`; returns why the interaction stopped early,
/// if it did.
async fn align_and_replay<R: Robot>(
    robot: &mut R,
    stage: &Stage,
    mut here: Pose,
    reference: Option<&ServoImage>,
    cfg: &SelfReplayConfig,
    out: &mut SolveOutcome,
) -> Result<Option<String>, SelfReplayError> {
    if cfg.test_time.fine_align
        && let Some(reference) = reference
    {
        let a = level_and_align(
            robot,
            reference,
            &stage.bottleneck,
            stage.gripper,
            &cfg.test_time.servo,
        )
        .await?;
        tracing::debug!(stage = stage.index, ?a, "fine alignment");
        out.alignments.push(a);
        here = robot.observe().await?.state.ee_pose;
    }
    out.interaction_starts.push(here);
    let (_, stopped) = replay_interaction(robot, stage, here, cfg.flight.move_speed).await?;
    out.replayed.push(stage.index);
    Ok(stopped)
}

/// One reaching step: the action for one control period. The next observation, or why the
/// reach must end (a refused action, a safety stop).
async fn reach_step<R: Robot>(
    robot: &mut R,
    action: &Pose,
    stage: &Stage,
    cfg: &SelfReplayConfig,
) -> Result<Result<Observation, String>, SelfReplayError> {
    let (r, next) = match robot
        .apply_action(*action, stage.gripper, cfg.flight.control_period_s)
        .await
    {
        Ok(r) => r,
        Err(InterfaceError::Rejected(m)) => return Ok(Err(format!("action refused: {m}"))),
        Err(e) => return Err(e.into()),
    };
    if matches!(
        r.outcome,
        MotionOutcome::ForceLimit | MotionOutcome::WorkspaceLimit
    ) {
        let why = format!("{:?} while reaching stage {}", r.outcome, stage.index);
        return Ok(Err(why));
    }
    Ok(Ok(next))
}

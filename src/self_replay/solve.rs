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
    if dz < 0.0 && cfg.descend_within_m > 0.0 && across > cfg.descend_within_m {
        dz = 0.0;
    }
    target.translation.z = current.translation.z + dz.clamp(-cfg.max_step_m, cfg.max_step_m);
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

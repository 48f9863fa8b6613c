//! MILES deployment (Algorithm 8): run the closed-loop policy until it keeps predicting the
//! identity, then, if a disturbance stopped collection at R < N, replay the rest of the demo.

use serde::{Deserialize, Serialize};

use crate::collection::{CollectError, Demonstration};
use crate::interfaces::{InterfaceError, MotionOutcome, Policy, Robot};
use crate::se3::is_identity;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct DeployConfig {
    /// Control period of the policy (the recording rate of the data it learnt from).
    pub control_period_s: f64,
    /// Convergence: this many consecutive predictions under these amounts
    /// (official code: 15 steps under 1 mm per axis).
    pub identity_steps: usize,
    pub identity_per_axis_m: f64,
    pub identity_rotation_rad: f64,
    /// Give up after this many policy steps.
    pub max_steps: usize,
    /// Speed of the demo replay after convergence.
    pub replay_speed: f64,
}

impl Default for DeployConfig {
    fn default() -> Self {
        Self {
            control_period_s: 0.1,
            identity_steps: 15,
            identity_per_axis_m: 0.001,
            identity_rotation_rad: 0.5f64.to_radians(),
            max_steps: 400,
            replay_speed: 0.05,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeployOutcome {
    pub policy_steps: usize,
    pub converged: bool,
    /// Demo waypoints replayed after the policy (N − 1 − R when R < N − 1).
    pub replayed: usize,
    /// Set when the arm stopped on a safety limit.
    pub aborted: Option<String>,
    /// Wall-clock rate of the control loop, steps per second.
    pub loop_hz: f64,
}

/// Algorithm 8.
pub async fn deploy<R: Robot, P: Policy>(
    robot: &mut R,
    policy: &mut P,
    demo: &Demonstration,
    r: usize,
    cfg: &DeployConfig,
) -> Result<DeployOutcome, CollectError> {
    policy.reset().await.map_err(CollectError::Perception)?;
    let started = std::time::Instant::now();
    let mut o = robot.observe().await.map_err(CollectError::Robot)?;
    let mut still = 0;
    let mut steps = 0;
    let mut aborted = None;
    while steps < cfg.max_steps {
        let (a, g) = policy.act(&o).await.map_err(CollectError::Perception)?;
        steps += 1;
        if is_identity(&a, cfg.identity_per_axis_m, cfg.identity_rotation_rad) {
            still += 1;
            if still >= cfg.identity_steps {
                break;
            }
        } else {
            still = 0;
        }
        let (out, next) = match robot.apply_action(a, g, cfg.control_period_s).await {
            Ok(r) => r,
            // The arm refused the step (out of its workspace, too large): the episode ends.
            Err(InterfaceError::Rejected(m)) => {
                aborted = Some(format!("action refused after {steps} steps: {m}"));
                break;
            }
            Err(e) => return Err(CollectError::Robot(e)),
        };
        if matches!(
            out.outcome,
            MotionOutcome::ForceLimit | MotionOutcome::WorkspaceLimit
        ) {
            aborted = Some(format!("{:?} after {steps} steps", out.outcome));
            break;
        }
        o = next;
    }
    let loop_hz = steps as f64 / started.elapsed().as_secs_f64().max(1e-9);
    let converged = still >= cfg.identity_steps;
    let mut replayed = 0;
    if aborted.is_none() && r + 1 < demo.len() {
        let here = robot
            .observe()
            .await
            .map_err(CollectError::Robot)?
            .state
            .ee_pose;
        let outcome = replay_demo_actions(robot, demo, r, here, cfg.replay_speed).await?;
        replayed = outcome.0;
        aborted = outcome.1;
    }
    Ok(DeployOutcome {
        policy_steps: steps,
        converged,
        replayed,
        aborted,
        loop_hz,
    })
}

/// Replays the demonstration's relative actions a_from .. a_{N-2} starting at `start` (open
/// loop): where the demo went relative to w_from, the arm goes relative to `start`. Returns the
/// number of waypoints replayed and why it stopped early, if it did.
pub async fn replay_demo_actions<R: Robot>(
    robot: &mut R,
    demo: &Demonstration,
    from: usize,
    start: crate::se3::Pose,
    speed: f64,
) -> Result<(usize, Option<String>), CollectError> {
    let mut target = start;
    let mut replayed = 0;
    for t in from..demo.len().saturating_sub(1) {
        target *= demo.action(t);
        let out = match robot.move_to(target, demo.grippers[t + 1], speed).await {
            Ok(out) => out,
            Err(InterfaceError::Rejected(m)) => {
                return Ok((
                    replayed,
                    Some(format!("replay refused at waypoint {}: {m}", t + 1)),
                ));
            }
            Err(e) => return Err(CollectError::Robot(e)),
        };
        replayed += 1;
        if out.outcome == MotionOutcome::ForceLimit {
            return Ok((
                replayed,
                Some(format!("force limit during replay at waypoint {}", t + 1)),
            ));
        }
    }
    Ok((replayed, None))
}

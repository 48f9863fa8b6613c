//! MILES deployment (MILES Algorithm 8): run the closed-loop policy until it keeps predicting
//! the identity, then, if a disturbance stopped collection at R < N, complete the task from
//! w_R ([`super::replay`]).

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::contact::{ContactSearchConfig, SearchOutcome};
use super::replay::complete_from_waypoint;
use crate::demonstration::Demonstration;
use crate::interfaces::{InterfaceError, MotionOutcome, Policy, Robot};
use crate::se3::is_identity;
use crate::servo::{ServoConfig, ServoError, ServoOutcome};

/// Why a deployment could not go on (a safety stop or a refused step is an outcome, not this).
#[derive(Debug, Error)]
pub enum DeployError {
    #[error("robot: {0}")]
    Robot(InterfaceError),
    #[error("policy: {0}")]
    Policy(InterfaceError),
    /// B.5's choice of demonstration ([`super::nearest`]) needs the perception service.
    #[error("perception: {0}")]
    Perception(InterfaceError),
    #[error("fine alignment at w_R: {0}")]
    Servo(ServoError),
}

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
    /// Beyond the paper: before the replay from w_R, level the hand to w_R's height and tilt
    /// and servo its wrist image onto the demonstration's image at w_R
    /// ([`crate::servo::align_to_reference`]), unless the hand grasped something on the way
    /// ([`super::replay::may_align_at`]). Insertions need sub-millimetre precision at w_R, and the policy
    /// comes to rest millimetres away: on usb_insertion the alignment takes the stop from
    /// ~4 mm to under a millimetre of w_R, and the contact search finds the rest.
    pub fine_align: bool,
    pub servo: ServoConfig,
    /// Beyond the paper: when a replayed step is blocked where the demonstration moved
    /// freely, feel for the opening across the motion ([`super::contact`]).
    pub contact_search: ContactSearchConfig,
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
            fine_align: true,
            // An insertion needs the turn too (usb_insertion: 12 mm wide, 0.4 mm clearance).
            servo: ServoConfig {
                turn: true,
                ..ServoConfig::default()
            },
            contact_search: ContactSearchConfig::default(),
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
    /// The fine alignment at w_R (`fine_align`), if it ran.
    #[serde(default)]
    pub alignment: Option<ServoOutcome>,
    /// Contact searches during the replay.
    #[serde(default)]
    pub searches: Vec<SearchOutcome>,
}

/// The closed-loop phase of Algorithm 8.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyPhase {
    pub steps: usize,
    /// The policy predicted the identity for `identity_steps` steps in a row.
    pub converged: bool,
    pub aborted: Option<String>,
    pub loop_hz: f64,
}

/// Algorithm 8, first half: run the policy closed loop from a fresh recurrent state until it
/// predicts the identity — no motion beyond the thresholds and the gripper as it is —
/// `identity_steps` times in a row (or `max_steps`, or the arm refuses).
pub async fn run_policy_until_identity<R: Robot, P: Policy>(
    robot: &mut R,
    policy: &mut P,
    cfg: &DeployConfig,
) -> Result<PolicyPhase, DeployError> {
    policy.reset().await.map_err(DeployError::Policy)?;
    let started = std::time::Instant::now();
    let mut o = robot.observe().await.map_err(DeployError::Robot)?;
    let mut still = 0;
    let mut steps = 0;
    let mut aborted = None;
    while steps < cfg.max_steps {
        let (a, g) = policy.act(&o).await.map_err(DeployError::Policy)?;
        steps += 1;
        // Identity means the whole action: no motion and no gripper change.
        if is_identity(&a, cfg.identity_per_axis_m, cfg.identity_rotation_rad)
            && g == o.state.gripper
        {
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
            Err(e) => return Err(DeployError::Robot(e)),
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
    Ok(PolicyPhase {
        steps,
        converged: still >= cfg.identity_steps,
        aborted,
        loop_hz: steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
    })
}

/// Algorithm 8: the policy until it predicts the identity, then — when collection stopped
/// at R < N − 1 — the demonstration's remaining actions replayed from where the policy stopped
/// ([`complete_from_waypoint`]).
pub async fn deploy<R: Robot, P: Policy>(
    robot: &mut R,
    policy: &mut P,
    demo: &Demonstration,
    r: usize,
    cfg: &DeployConfig,
) -> Result<DeployOutcome, DeployError> {
    let phase = run_policy_until_identity(robot, policy, cfg).await?;
    let mut out = DeployOutcome::after_policy(phase);
    if out.aborted.is_none() {
        replay_tail(robot, demo, r, cfg, &mut out).await?;
    }
    Ok(out)
}

impl DeployOutcome {
    /// Algorithm 8 after its closed-loop phase, nothing replayed yet.
    pub(super) fn after_policy(phase: PolicyPhase) -> Self {
        Self {
            policy_steps: phase.steps,
            converged: phase.converged,
            replayed: 0,
            aborted: phase.aborted,
            loop_hz: phase.loop_hz,
            alignment: None,
            searches: vec![],
        }
    }
}

/// Algorithm 8's second half into `out`: when collection stopped at R < N − 1, the
/// demonstration's remaining actions from where the policy stopped.
pub(super) async fn replay_tail<R: Robot>(
    robot: &mut R,
    demo: &Demonstration,
    r: usize,
    cfg: &DeployConfig,
    out: &mut DeployOutcome,
) -> Result<(), DeployError> {
    if r + 1 < demo.len() {
        let done = complete_from_waypoint(robot, demo, r, cfg).await?;
        out.alignment = done.alignment;
        out.replayed = done.replay.replayed;
        out.aborted = done.replay.aborted;
        out.searches = done.replay.searches;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::miles::replay::{ReplayOutcome, may_align_at, replay_demo_actions};
    use crate::robot::Gripper;
    use crate::se3::{Pose, pose_error};
    use crate::testing::{KinematicArm, ServoingPolicy, block_on, observation, pose};

    fn demo() -> Demonstration {
        let poses: Vec<Pose> = (0..5).map(|k| pose(0.01 * k as f64, 0.0, 0.2)).collect();
        Demonstration {
            task: "t".into(),
            grippers: vec![Gripper::Open; poses.len()],
            observations: poses
                .iter()
                .map(|p| observation(*p, Gripper::Open))
                .collect(),
            waypoints: poses,
        }
    }

    #[test]
    fn the_policy_runs_until_it_predicts_identity_then_the_demo_is_replayed_from_there() {
        let d = demo();
        // The scene moved by 1 cm in y: the policy servoes to w_2 as it is in this scene.
        let target = pose(0.02, 0.01, 0.2);
        let mut arm = KinematicArm::at(pose(-0.01, 0.03, 0.23));
        let mut policy = ServoingPolicy {
            target,
            drift: false,
            resets: 0,
        };
        // The paper's algorithm: no fine alignment.
        let cfg = DeployConfig {
            fine_align: false,
            ..Default::default()
        };
        let out = block_on(deploy(&mut arm, &mut policy, &d, 2, &cfg)).unwrap();
        assert!(out.converged);
        assert_eq!(policy.resets, 1);
        assert!(
            out.policy_steps >= cfg.identity_steps && out.policy_steps < 40,
            "{out:?}"
        );
        // a_2, a_3 replayed relative to the stop pose: w_3 and w_4 shifted by the scene's 1 cm.
        assert_eq!(out.replayed, 2);
        assert_eq!(arm.moves.len(), 2);
        for (m, k) in arm.moves.iter().zip([3, 4]) {
            let mut expected = d.waypoints[k];
            expected.translation.vector.y += 0.01;
            assert!(pose_error(m, &expected).translation_m < 1e-6, "{m:?}");
        }
        assert!(out.aborted.is_none());
    }

    #[test]
    fn a_policy_that_never_settles_stops_at_the_step_limit() {
        let d = demo();
        let mut arm = KinematicArm::at(d.waypoints[0]);
        let mut policy = ServoingPolicy {
            target: d.waypoints[0],
            drift: true,
            resets: 0,
        };
        let cfg = DeployConfig {
            max_steps: 30,
            ..Default::default()
        };
        let phase = block_on(run_policy_until_identity(&mut arm, &mut policy, &cfg)).unwrap();
        assert_eq!(phase.steps, 30);
        assert!(!phase.converged);
        assert!((arm.pose.translation.x - 0.06).abs() < 1e-9);
    }

    /// A demonstration that goes straight down 10 mm into a hole in a plate at z = 0.
    fn insertion_demo() -> Demonstration {
        let poses: Vec<Pose> = (0..6)
            .map(|k| pose(0.0, 0.0, 0.004 - 0.002 * k as f64))
            .collect();
        let mut d = demo();
        d.grippers = vec![Gripper::Close; poses.len()];
        d.observations.truncate(1);
        d.observations
            .resize(poses.len(), d.observations[0].clone());
        d.waypoints = poses;
        d
    }

    /// The whole insertion demo replayed over a plate with a hole at `hole`; where it ended.
    fn replay_over_plate(
        d: &Demonstration,
        hole: (f64, f64),
        search: &ContactSearchConfig,
    ) -> (ReplayOutcome, Pose) {
        let mut arm = crate::testing::Plate {
            pose: d.waypoints[0],
            hole,
            moves: 0,
        };
        let out = block_on(replay_demo_actions(
            &mut arm,
            d,
            0,
            d.waypoints[0],
            0.05,
            search,
        ));
        (out.unwrap(), arm.pose)
    }

    #[test]
    fn a_blocked_replay_feels_for_the_opening_and_carries_the_offset_on() {
        let d = insertion_demo();
        let (out, end) = replay_over_plate(&d, (0.0009, 0.0004), &ContactSearchConfig::default());
        assert_eq!(out.replayed, 5, "{out:?}");
        assert!(out.aborted.is_none());
        assert_eq!(out.searches.len(), 1);
        assert_eq!(out.searches[0].waypoint, 3);
        let t = end.translation.vector;
        assert!(
            (t.x - 0.0009).abs() < 4e-4 && (t.y - 0.0004).abs() < 4e-4,
            "{t:?}"
        );
        assert!((t.z + 0.006).abs() < 1e-9);

        // Open loop, the same replay ends on the plate.
        let (out, end) = replay_over_plate(&d, (0.0009, 0.0004), &ContactSearchConfig::off());
        assert!(out.searches.is_empty());
        assert_eq!(end.translation.z, 0.0);
    }

    #[test]
    fn the_fine_alignment_never_drags_what_the_hand_grasped_on_the_way() {
        let mut d = demo();
        assert!(may_align_at(&d, 3));
        d.grippers[2] = Gripper::Close;
        assert!(may_align_at(&d, 1));
        assert!(!may_align_at(&d, 3));
    }

    #[test]
    fn a_search_that_finds_nothing_lets_the_replay_go_on_open_loop() {
        let d = insertion_demo();
        let (out, end) = replay_over_plate(&d, (0.01, 0.0), &ContactSearchConfig::default());
        // One search (at the first blocked step), none after it; every step replayed.
        assert_eq!(out.searches.len(), 1, "{out:?}");
        assert!(out.searches[0].found.is_none());
        assert_eq!(out.replayed, 5);
        assert!(out.aborted.is_none());
        assert_eq!(end.translation.vector, nalgebra::Vector3::zeros());
    }
}

//! MILES B.6: a task in stages with a policy per stage. "After the policy for picking the
//! bread has been executed, the robot returns to its default position, and then uses the
//! coarse pose estimation ... to approach the toaster", where the next stage's policy takes
//! over. Per stage: B.1 to that stage's demonstration start ([`reach_demo_start`]), then
//! Algorithm 8 with that stage's policy, demonstration and R ([`deploy()`]); between stages,
//! [`return_to_default_pose`]. The gripper is never changed by the chain itself: what a stage
//! picked up stays held.

use serde::{Deserialize, Serialize};

use super::coarse_pose::{ReachConfig, RgbdCamera, RgbdLook, reach_demo_start};
use super::deploy::{DeployConfig, DeployError, DeployOutcome, deploy};
use crate::demonstration::Demonstration;
use crate::interfaces::{InterfaceError, MoveResult, Policy, Robot};
use crate::robot::Gripper;
use crate::se3::Pose;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ChainConfig {
    /// Before going to the default pose, straight up by this much (clear of what the stage
    /// left behind), metres.
    pub lift_m: f64,
    /// Speed of the return, m/s.
    pub speed: f64,
}

impl Default for ChainConfig {
    fn default() -> Self {
        Self {
            lift_m: 0.05,
            speed: 0.1,
        }
    }
}

/// What one stage needs at test time: its demonstration, where its collection stopped (R),
/// its first RGB-D view and start pose (B.1's target), and the gripper its demonstration
/// starts with (closed for a stage that starts holding what the last one picked up).
#[derive(Debug, Clone, Copy)]
pub struct StagePlan<'a> {
    pub demo: &'a Demonstration,
    pub r: usize,
    pub look: &'a RgbdLook,
    pub start: Pose,
    pub gripper: Gripper,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageOutcome {
    /// Where B.1 brought the arm; `None` when its estimate failed (the stage then runs from
    /// where the arm is, as a single-stage episode does).
    pub reached: Option<Pose>,
    pub reach_error: Option<String>,
    /// The gripper did not match the stage's start (nothing held where the stage expects
    /// it): the stage did not run.
    pub gripper_mismatch: bool,
    pub deploy: Option<DeployOutcome>,
}

impl StageOutcome {
    /// The chain can go on after this stage: it ran and did not stop on a safety limit.
    pub fn ran_through(&self) -> bool {
        self.deploy.as_ref().is_some_and(|d| d.aborted.is_none())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainOutcome {
    pub stages: Vec<StageOutcome>,
    /// Where each return to the default pose ended, one before each stage after the first.
    pub returns: Vec<Pose>,
}

/// Up by `lift_m`, then to `default` — with the gripper as it is, so a picked object stays in
/// the hand.
pub async fn return_to_default_pose<R: Robot>(
    robot: &mut R,
    default: &Pose,
    cfg: &ChainConfig,
) -> Result<MoveResult, InterfaceError> {
    let state = robot.observe().await?.state;
    let up = nalgebra::Translation3::new(0.0, 0.0, cfg.lift_m) * state.ee_pose;
    robot.move_to(up, state.gripper, cfg.speed).await?;
    robot.move_to(*default, state.gripper, cfg.speed).await
}

/// Where a stage starts from: the gripper checked against the stage's start, then B.1 to it.
#[derive(Debug, Clone, PartialEq)]
pub enum StageStart {
    /// B.1 brought the arm to the stage's start (as estimated).
    Reached(Pose),
    /// B.1's estimate failed, or the robot refused the move it led to (outside its
    /// workspace): the stage runs from where the arm is, as a single-stage episode does.
    EstimateFailed(String),
    /// The gripper does not match the stage's start (nothing held where the stage expects it):
    /// the stage must not run.
    GripperMismatch,
}

/// The gripper (proprioception) against the stage's start, then B.1 to that start.
pub async fn reach_stage_start<R: RgbdCamera>(
    robot: &mut R,
    plan: &StagePlan<'_>,
    reach: &ReachConfig,
) -> Result<StageStart, InterfaceError> {
    let gripper = robot.observe().await?.state.gripper;
    if gripper != plan.gripper {
        return Ok(StageStart::GripperMismatch);
    }
    match reach_demo_start(robot, plan.look, &plan.start, plan.gripper, reach).await {
        Ok(r) => Ok(StageStart::Reached(r.pose)),
        Err(e) => e.episode_goes_on().map(StageStart::EstimateFailed),
    }
}

/// One stage: [`reach_stage_start`], then Algorithm 8 with its policy (not when the gripper
/// does not match: the stage stops before it moves).
pub async fn deploy_stage<R: RgbdCamera, P: Policy>(
    robot: &mut R,
    policy: &mut P,
    plan: &StagePlan<'_>,
    reach: &ReachConfig,
    cfg: &DeployConfig,
) -> Result<StageOutcome, DeployError> {
    let start = reach_stage_start(robot, plan, reach)
        .await
        .map_err(DeployError::Robot)?;
    let (reached, reach_error) = match &start {
        StageStart::GripperMismatch => {
            return Ok(StageOutcome {
                reached: None,
                reach_error: None,
                gripper_mismatch: true,
                deploy: None,
            });
        }
        StageStart::Reached(p) => (Some(*p), None),
        StageStart::EstimateFailed(e) => (None, Some(e.clone())),
    };
    let deploy = deploy(robot, policy, plan.demo, plan.r, cfg).await?;
    Ok(StageOutcome {
        reached,
        reach_error,
        gripper_mismatch: false,
        deploy: Some(deploy),
    })
}

/// MILES B.6: the stages in order, [`return_to_default_pose`] before each one after the first;
/// the chain ends after a stage that did not run through.
pub async fn deploy_stages<R: RgbdCamera, P: Policy>(
    robot: &mut R,
    policies: &mut [P],
    stages: &[StagePlan<'_>],
    default: &Pose,
    chain: &ChainConfig,
    reach: &ReachConfig,
    cfg: &DeployConfig,
) -> Result<ChainOutcome, DeployError> {
    assert_eq!(policies.len(), stages.len(), "a policy per stage");
    let mut out = ChainOutcome {
        stages: vec![],
        returns: vec![],
    };
    for (n, (plan, policy)) in stages.iter().zip(policies.iter_mut()).enumerate() {
        if n > 0 {
            let back = return_to_default_pose(robot, default, chain)
                .await
                .map_err(DeployError::Robot)?;
            out.returns.push(back.pose);
        }
        let stage = deploy_stage(robot, policy, plan, reach, cfg).await?;
        let go_on = stage.ran_through();
        out.stages.push(stage);
        if !go_on {
            break;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::Observation;
    use crate::se3::{pose_error, pose_from_xyz_rotvec};
    use crate::testing::{KinematicArm, RgbdKinematicArm, block_on, observation};

    fn looking_down(x: f64, y: f64, z: f64) -> Pose {
        pose_from_xyz_rotvec([x, y, z], [std::f64::consts::PI, 0.0, 0.0])
    }

    /// Servoes to `target` in 4 mm steps, keeping the gripper as observed, then closes it once
    /// there if `grasp` (a learnt pick).
    struct Servo {
        target: Pose,
        grasp: bool,
    }

    impl Policy for Servo {
        async fn reset(&mut self) -> Result<(), InterfaceError> {
            Ok(())
        }
        async fn act(&mut self, o: &Observation) -> Result<(Pose, Gripper), InterfaceError> {
            let d = o.state.ee_pose.inverse() * self.target;
            let t = d.translation.vector;
            let step = if t.norm() > 0.004 {
                t * (0.004 / t.norm())
            } else {
                t
            };
            let g = if self.grasp && t.norm() < 1e-6 {
                Gripper::Close
            } else {
                o.state.gripper
            };
            Ok((nalgebra::Translation3::from(step).into(), g))
        }
    }

    /// A stage's demonstration: its start, then straight down 2 cm in two waypoints.
    fn stage_demo(start: Pose, grippers: [Gripper; 3]) -> Demonstration {
        let waypoints: Vec<Pose> = (0..3)
            .map(|k| nalgebra::Translation3::new(0.0, 0.0, -0.01 * k as f64) * start)
            .collect();
        Demonstration {
            task: "t".into(),
            observations: waypoints
                .iter()
                .zip(grippers)
                .map(|(p, g)| observation(*p, g))
                .collect(),
            grippers: grippers.to_vec(),
            waypoints,
        }
    }

    #[test]
    fn stages_are_linked_through_the_default_pose() {
        use Gripper::{Close, Open};
        let (dx, dy, yaw) = (0.02, -0.01, 10f64.to_radians());
        // The demonstrations' first views, over the scene where it was.
        let starts = [looking_down(0.0, 0.0, 0.3), looking_down(-0.03, 0.01, 0.3)];
        let look = |start: Pose| {
            let mut arm = RgbdKinematicArm {
                arm: KinematicArm::at(start),
                scene: (0.0, 0.0, 0.0),
                size: 128,
            };
            block_on(arm.look()).unwrap()
        };
        let looks = [look(starts[0]), look(starts[1])];
        let demos = [
            stage_demo(starts[0], [Open, Close, Close]),
            stage_demo(starts[1], [Close, Close, Open]),
        ];
        let plans = [
            StagePlan {
                demo: &demos[0],
                r: 1,
                look: &looks[0],
                start: starts[0],
                gripper: Open,
            },
            StagePlan {
                demo: &demos[1],
                r: 1,
                look: &looks[1],
                start: starts[1],
                gripper: Close,
            },
        ];
        // The scene has moved: each stage's start is carried along with it.
        let motion = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(dx, dy, 0.0),
            nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), yaw),
        );
        let moved: Vec<Pose> = starts.iter().map(|s| motion * s).collect();
        let default = looking_down(0.1, 0.1, 0.35);
        let mut robot = RgbdKinematicArm {
            arm: KinematicArm::at(looking_down(0.05, 0.05, 0.33)),
            scene: (dx, dy, yaw),
            size: 128,
        };
        let mut policies = [
            Servo {
                target: demos[0].waypoints[1],
                grasp: true,
            },
            Servo {
                target: demos[1].waypoints[1],
                grasp: false,
            },
        ];
        // The learnt policies end where w_R is in the moved scene.
        policies[0].target = motion * demos[0].waypoints[1];
        policies[1].target = motion * demos[1].waypoints[1];
        let cfg = DeployConfig {
            fine_align: false,
            ..Default::default()
        };
        let out = block_on(deploy_stages(
            &mut robot,
            &mut policies,
            &plans,
            &default,
            &ChainConfig::default(),
            &ReachConfig::default(),
            &cfg,
        ))
        .unwrap();
        assert_eq!(out.stages.len(), 2, "{out:?}");
        for (stage, start) in out.stages.iter().zip(&moved) {
            let reached = stage.reached.expect("B.1 ran");
            // B.1 is coarse (millimetres on this synthetic scene); the policy does the rest.
            assert!(
                pose_error(&reached, start).translation_m < 0.01,
                "{reached:?} vs {start:?}"
            );
            assert!(stage.ran_through(), "{stage:?}");
        }
        // Stage 0 picked the object up, and the return kept it: stage 1 started holding it.
        assert!(!out.stages[1].gripper_mismatch);
        assert_eq!(out.returns.len(), 1);
        assert!(pose_error(&out.returns[0], &default).translation_m < 1e-9);
        assert!(
            robot
                .arm
                .moves
                .iter()
                .any(|m| pose_error(m, &default).translation_m < 1e-9)
        );
        // Stage 1's replayed tail opened the gripper last: the object was released at the end.
        assert_eq!(robot.arm.gripper, Open);
        assert_eq!(robot.arm.releases.len(), 1);
    }

    #[test]
    fn a_gripper_mismatch_stops_the_chain_before_the_stage_moves() {
        use Gripper::{Close, Open};
        let start = looking_down(0.0, 0.0, 0.3);
        let mut probe = RgbdKinematicArm {
            arm: KinematicArm::at(start),
            scene: (0.0, 0.0, 0.0),
            size: 64,
        };
        let look = block_on(probe.look()).unwrap();
        let demo = stage_demo(start, [Close, Close, Open]);
        let plan = StagePlan {
            demo: &demo,
            r: 1,
            look: &look,
            start,
            gripper: Close,
        };
        // Stage 0's pick failed: the hand is open where stage 1 expects the object in it.
        let mut robot = probe;
        let moves_before = robot.arm.moves.len();
        let mut policy = Servo {
            target: start,
            grasp: false,
        };
        let out = block_on(deploy_stage(
            &mut robot,
            &mut policy,
            &plan,
            &ReachConfig::default(),
            &DeployConfig::default(),
        ))
        .unwrap();
        assert!(out.gripper_mismatch && out.deploy.is_none() && !out.ran_through());
        assert_eq!(robot.arm.moves.len(), moves_before);
    }
}

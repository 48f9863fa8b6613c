//! MILES Algorithm 8, second half: from where the policy stopped, the fine alignment at w_R
//! (beyond the paper) and the demonstration's remaining actions replayed, with a contact search
//! where a replayed step is blocked.

use serde::{Deserialize, Serialize};

use super::contact::{ContactSearchConfig, SearchOutcome, check_blocked, search_for_opening};
use super::deploy::{DeployConfig, DeployError};
use crate::demonstration::Demonstration;
use crate::interfaces::{InterfaceError, MotionOutcome, Robot};
use crate::robot::Gripper;
use crate::se3::Pose;
use crate::servo::{ServoError, ServoOutcome, level_and_align};
use crate::vision::ServoImage;

/// What Algorithm 8 did after the policy stopped.
#[derive(Debug, Clone, PartialEq)]
pub struct Completion {
    /// The fine alignment at w_R, if it ran.
    pub alignment: Option<ServoOutcome>,
    /// Where the replay started (the policy's stop, or where the alignment left the hand).
    pub start: Pose,
    pub replay: ReplayOutcome,
}

/// Whether the fine alignment may move the hand at w_r: only if it holds nothing it picked
/// up from the scene on the way (no gripper change before w_r). Its calibration moves the
/// hand a centimetre and turns it 4°, which would drag a grasped lid on its hinge; a tool
/// held from the start (the USB stick) moves with the hand and is fine.
pub fn may_align_at(demo: &Demonstration, r: usize) -> bool {
    demo.grippers
        .get(..=r)
        .is_some_and(|g| g.iter().all(|&x| x == g[0]))
}

/// Algorithm 8, second half: from where the policy stopped, optionally the fine alignment at
/// w_R ([`align_at_waypoint`], when `fine_align` and [`may_align_at`]), then a_R .. a_{N−2}
/// replayed ([`replay_demo_actions`], with the contact search).
pub async fn complete_from_waypoint<R: Robot>(
    robot: &mut R,
    demo: &Demonstration,
    r: usize,
    cfg: &DeployConfig,
) -> Result<Completion, DeployError> {
    let alignment = if cfg.fine_align && may_align_at(demo, r) {
        Some(align_at_waypoint(robot, demo, r, cfg).await?)
    } else {
        None
    };
    let start = robot
        .observe()
        .await
        .map_err(DeployError::Robot)?
        .state
        .ee_pose;
    let replay =
        replay_demo_actions(robot, demo, r, start, cfg.replay_speed, &cfg.contact_search).await?;
    Ok(Completion {
        alignment,
        start,
        replay,
    })
}

/// `fine_align`: levels the hand to w_r's height and tilt, then servoes its wrist image onto
/// the demonstration's image at w_r.
pub async fn align_at_waypoint<R: Robot>(
    robot: &mut R,
    demo: &Demonstration,
    r: usize,
    cfg: &DeployConfig,
) -> Result<ServoOutcome, DeployError> {
    let reference = ServoImage::from_image(&demo.observations[r].wrist_rgb)
        .map_err(|e| DeployError::Servo(e.into()))?;
    level_and_align(
        robot,
        &reference,
        &demo.waypoints[r],
        demo.grippers[r],
        &cfg.servo,
    )
    .await
    .map_err(|e| match e {
        ServoError::Robot(e) => DeployError::Robot(e),
        other => DeployError::Servo(other),
    })
}

/// How a replay went.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReplayOutcome {
    /// Waypoints replayed.
    pub replayed: usize,
    /// Why it stopped early, if it did.
    pub aborted: Option<String>,
    /// The contact searches on the way, in order.
    pub searches: Vec<SearchOutcome>,
}

fn shifted(p: &Pose, by: &nalgebra::Vector3<f64>) -> Pose {
    let mut q = *p;
    q.translation.vector += by;
    q
}

/// Replays the demonstration's relative actions a_from .. a_{N-2} starting at `start` (open
/// loop): where the demo went relative to w_from, the arm goes relative to `start`. A step
/// blocked where the demonstration moved freely starts a contact search (`search`); the
/// offset it finds carries over to the rest of the replay. A search that finds nothing ends
/// the searching, not the replay.
pub async fn replay_demo_actions<R: Robot>(
    robot: &mut R,
    demo: &Demonstration,
    from: usize,
    start: Pose,
    speed: f64,
    search: &ContactSearchConfig,
) -> Result<ReplayOutcome, DeployError> {
    let mut target = start;
    let mut offset = nalgebra::Vector3::zeros();
    let mut out = ReplayOutcome::default();
    let mut gave_up = false;
    for t in from..demo.len().saturating_sub(1) {
        let previous = shifted(&target, &offset);
        target *= demo.action(t);
        let gripper: Gripper = demo.grippers[t + 1];
        loop {
            let goal = shifted(&target, &offset);
            let res = match robot.move_to(goal, gripper, speed).await {
                Ok(res) => res,
                Err(InterfaceError::Rejected(m)) => {
                    out.aborted = Some(format!("replay refused at waypoint {}: {m}", t + 1));
                    return Ok(out);
                }
                Err(e) => return Err(DeployError::Robot(e)),
            };
            if res.outcome == MotionOutcome::ForceLimit {
                out.replayed += 1;
                out.aborted = Some(format!("force limit during replay at waypoint {}", t + 1));
                return Ok(out);
            }
            let demo_force = demo.observations[t + 1].state.wrench.force_norm();
            if !gave_up
                && out.searches.len() < search.max_searches
                && check_blocked(&previous, &goal, &res.pose, demo_force, search)
            {
                let direction = goal.translation.vector - previous.translation.vector;
                let s = search_for_opening(robot, &res.pose, &direction, gripper, t + 1, search)
                    .await
                    .map_err(DeployError::Robot)?;
                let found = s.found;
                out.searches.push(s);
                if let Some(o) = found {
                    // In the opening: the same step again, from there.
                    offset += o;
                } else {
                    // Nothing nearby: no more searching in this replay, which goes on open
                    // loop as the paper's does (a placement on a rim may still fall right).
                    gave_up = true;
                }
                continue;
            }
            break;
        }
        out.replayed += 1;
    }
    Ok(out)
}

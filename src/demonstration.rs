//! The one demonstration as MILES uses it: waypoints, the gripper at each, the observation
//! recorded there, and the actions between them.

use crate::robot::{Gripper, Observation};
use crate::se3::{Pose, pose_error, relative_pose};

/// The single demonstration as collection uses it: waypoints w_0..w_{N-1} (EE poses), the
/// gripper state at each, and the observation o_k recorded there.
#[derive(Debug, Clone)]
pub struct Demonstration {
    pub task: String,
    pub waypoints: Vec<Pose>,
    pub grippers: Vec<Gripper>,
    pub observations: Vec<Observation>,
}

impl Demonstration {
    /// From recorded frames: frames where the arm stands still (within 0.3 mm and 0.2° of the
    /// last frame kept, same gripper state) dropped, then subsampled evenly to at most
    /// `max_waypoints`, keeping the first frame and every frame where the gripper changes.
    ///
    /// Why drop the still frames: a demonstrator that waits (for the gripper to close, say)
    /// records identity actions in the middle of the task, and deployment reads a policy that
    /// predicts the identity as "done" — it would stop where the demonstration paused.
    pub fn from_observations(task: &str, frames: Vec<Observation>, max_waypoints: usize) -> Self {
        let mut moving: Vec<usize> = vec![];
        for i in 0..frames.len() {
            let keep = match moving.last() {
                None => true,
                Some(&j) => {
                    let e = pose_error(&frames[j].state.ee_pose, &frames[i].state.ee_pose);
                    frames[i].state.gripper != frames[j].state.gripper
                        || e.translation_m > 3e-4
                        || e.rotation_rad > 0.2f64.to_radians()
                }
            };
            if keep {
                moving.push(i);
            }
        }
        let n = moving.len();
        let mut keep: Vec<usize> = if n <= max_waypoints.max(2) {
            (0..n).collect()
        } else {
            let m = max_waypoints.max(2);
            (0..m).map(|i| i * (n - 1) / (m - 1)).collect()
        };
        for i in 1..n {
            if frames[moving[i]].state.gripper != frames[moving[i - 1]].state.gripper {
                keep.push(i);
                keep.push(i - 1);
            }
        }
        keep.sort_unstable();
        keep.dedup();
        let keep: Vec<usize> = keep.into_iter().map(|i| moving[i]).collect();
        let observations: Vec<Observation> = keep.into_iter().map(|i| frames[i].clone()).collect();
        Self {
            task: task.into(),
            waypoints: observations.iter().map(|o| o.state.ee_pose).collect(),
            grippers: observations.iter().map(|o| o.state.gripper).collect(),
            observations,
        }
    }

    /// N, the number of waypoints.
    pub fn len(&self) -> usize {
        self.waypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.waypoints.is_empty()
    }

    /// The demo's action a_k: from w_k to w_{k+1}, relative, in the EE frame.
    pub fn action(&self, k: usize) -> Pose {
        relative_pose(&self.waypoints[k], &self.waypoints[k + 1])
    }

    /// The perception reference id of waypoint k's image.
    pub fn reference_id(&self, k: usize) -> String {
        format!("demo-{}-{k}", self.task)
    }
}

//! Stages of a demonstration: where each bottleneck is, and the interaction replayed from it
//! ("replicate object interaction").

use serde::{Deserialize, Serialize};

use super::{SelfReplayConfig, SelfReplayError};
use crate::interfaces::{InterfaceError, MotionOutcome, Robot};
use crate::robot::{Gripper, Observation};
use crate::se3::{Pose, pose_error, relative_pose};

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
    /// The demonstration's approach reduced to its corners: the fewest of its poses whose
    /// straight segments stay within `tolerance_m` of the demonstrated path
    /// (Ramer–Douglas–Peucker on positions), first and last (the bottleneck) kept. The way to
    /// the bottleneck that the demonstration showed free, in a few moves.
    pub fn approach_corners(&self, tolerance_m: f64) -> Vec<Pose> {
        if self.approach.len() < 2 {
            return vec![self.bottleneck];
        }
        let mut keep = vec![false; self.approach.len()];
        keep[0] = true;
        keep[self.approach.len() - 1] = true;
        keep_corners(
            &self.approach,
            0,
            self.approach.len() - 1,
            tolerance_m,
            &mut keep,
        );
        self.approach
            .iter()
            .zip(keep)
            .filter_map(|(p, k)| k.then_some(*p))
            .collect()
    }

    /// The interaction as relative actions between its consecutive poses (what is replayed).
    pub fn interaction_actions(&self) -> Vec<(Pose, Gripper)> {
        self.interaction
            .windows(2)
            .map(|w| (relative_pose(&w[0].0, &w[1].0), w[1].1))
            .collect()
    }
}

/// Ramer–Douglas–Peucker between `path[a]` and `path[b]` (both kept): the pose farthest from
/// the straight segment is kept when it lies over `tolerance_m` off, and both halves recurse.
fn keep_corners(path: &[Pose], a: usize, b: usize, tolerance_m: f64, keep: &mut [bool]) {
    let (pa, pb) = (path[a].translation.vector, path[b].translation.vector);
    let off = |p: &Pose| {
        let (v, ab) = (p.translation.vector - pa, pb - pa);
        let t = (v.dot(&ab) / ab.norm_squared().max(1e-18)).clamp(0.0, 1.0);
        (v - ab * t).norm()
    };
    let Some((far, d)) = (a + 1..b)
        .map(|i| (i, off(&path[i])))
        .max_by(|x, y| x.1.total_cmp(&y.1))
    else {
        return;
    };
    if d > tolerance_m {
        keep[far] = true;
        keep_corners(path, a, far, tolerance_m, keep);
        keep_corners(path, far, b, tolerance_m, keep);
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
            .find(|&j| distance(&frames[j], &frames[event]) >= cfg.segmentation.retreat_m - 1e-9)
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
                    .find(|&j| {
                        distance(&frames[j], &frames[e]) >= cfg.segmentation.approach_m - 1e-9
                    })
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

/// A scripted move (an interaction's, a relocation's) that ended like this must not go on.
pub(super) fn stops_interaction(outcome: MotionOutcome) -> bool {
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

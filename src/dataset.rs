//! Training data as the learners see it: episodes of (wrist RGB, force-torque, proprioception,
//! action) frames, and the checks a trainer runs before it spends minutes on bad input.
//!
//! This is the reader interface between collection (the orchestrator writes episodes through
//! the `miles-store` crate) and training (the trainer reads them back). Pure data; no I/O here.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::action::action_from_pose;
use crate::robot::{Gripper, Image, ImageEncoding, Observation, RobotState, Wrench};
use crate::se3::relative_pose;

/// What produced an episode; the learners weigh or filter by it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeKind {
    /// The human demonstration itself.
    Demo,
    /// A MILES augmentation trajectory (out to a sampled pose, back to the waypoint),
    /// fused with the demo's tail.
    Augmentation,
    /// A Self-Replay reaching trajectory (random pose back to a stage's bottleneck).
    SelfReplay,
}

/// One recorded step.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Wrist RGB, row-major, `height × width × 3`.
    pub rgb: Vec<u8>,
    /// Force (N) and torque (Nm) at the wrist, end-effector frame.
    pub wrench: [f32; 6],
    /// End-effector pose: position (m) and unit quaternion (x, y, z, w).
    pub ee_pose: [f32; 7],
    /// The action taken from this frame: relative end-effector transform (translation m,
    /// rotation vector rad, end-effector frame) and gripper (1 = closed).
    pub action: [f32; 7],
    /// Self-Replay labels: the stage this frame belongs to, and whether the bottleneck is reached.
    pub stage: u32,
    pub reached: bool,
}

/// One episode's frames and where they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub index: u64,
    pub kind: EpisodeKind,
    pub task: String,
    /// The demo waypoint an augmentation starts from (MILES), or the stage (Self-Replay).
    pub waypoint: Option<u32>,
    pub width: u32,
    pub height: u32,
    pub fps: f32,
    pub frames: Vec<Frame>,
}

#[derive(Debug, Error, PartialEq)]
pub enum DatasetError {
    #[error("the dataset has no frames")]
    Empty,
    #[error(
        "episode {episode} is {width}x{height} but episode {first} is {first_width}x{first_height}: every image in a dataset must have one size"
    )]
    MismatchedImageSize {
        episode: u64,
        width: u32,
        height: u32,
        first: u64,
        first_width: u32,
        first_height: u32,
    },
    #[error(
        "episode {episode} frame {frame}: image has {got} bytes, expected {expected} ({width}x{height} RGB)"
    )]
    BadImage {
        episode: u64,
        frame: usize,
        got: usize,
        expected: usize,
        width: u32,
        height: u32,
    },
    #[error("episode {episode} frame {frame}: {field} is not finite ({value})")]
    NotFinite {
        episode: u64,
        frame: usize,
        field: &'static str,
        value: f32,
    },
}

/// Per-component mean / std / min / max over every frame (LeRobot's `meta/stats.json` fields).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl Stats {
    pub fn of<const N: usize>(rows: impl Iterator<Item = [f32; N]>) -> Self {
        let mut n = 0f64;
        let mut sum = [0f64; N];
        let mut sq = [0f64; N];
        let mut min = [f32::INFINITY; N];
        let mut max = [f32::NEG_INFINITY; N];
        for r in rows {
            n += 1.0;
            for i in 0..N {
                sum[i] += r[i] as f64;
                sq[i] += (r[i] as f64).powi(2);
                min[i] = min[i].min(r[i]);
                max[i] = max[i].max(r[i]);
            }
        }
        let n = n.max(1.0);
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std = (0..N)
            .map(|i| ((sq[i] / n - (sum[i] / n).powi(2)).max(0.0)).sqrt() as f32)
            .collect();
        Self {
            mean,
            std,
            min: min.to_vec(),
            max: max.to_vec(),
        }
    }
}

/// Checks a trainer runs first: frames exist, one image size, image buffers match it, every
/// number finite. Returns the common `(width, height)`.
pub fn validate_episodes(episodes: &[Episode]) -> Result<(u32, u32), DatasetError> {
    let first = episodes
        .iter()
        .find(|e| !e.frames.is_empty())
        .ok_or(DatasetError::Empty)?;
    for e in episodes {
        if e.frames.is_empty() {
            continue;
        }
        if (e.width, e.height) != (first.width, first.height) {
            return Err(DatasetError::MismatchedImageSize {
                episode: e.index,
                width: e.width,
                height: e.height,
                first: first.index,
                first_width: first.width,
                first_height: first.height,
            });
        }
        let expected = (e.width * e.height * 3) as usize;
        for (i, f) in e.frames.iter().enumerate() {
            if f.rgb.len() != expected {
                return Err(DatasetError::BadImage {
                    episode: e.index,
                    frame: i,
                    got: f.rgb.len(),
                    expected,
                    width: e.width,
                    height: e.height,
                });
            }
            for (field, values) in [
                ("action", &f.action[..]),
                ("wrench", &f.wrench[..]),
                ("ee_pose", &f.ee_pose[..]),
            ] {
                if let Some(v) = values.iter().find(|v| !v.is_finite()) {
                    return Err(DatasetError::NotFinite {
                        episode: e.index,
                        frame: i,
                        field,
                        value: *v,
                    });
                }
            }
        }
    }
    Ok((first.width, first.height))
}

/// A recorded trajectory (observations at the recording rate, RGB8 wrist images) as an episode:
/// each frame's action is the relative end-effector transform to the next frame's pose, with
/// the next frame's gripper state (MILES: actions inferred from consecutive poses). The last
/// frame's action is the identity — "stay", which is also what deployment waits for.
/// `stages[i]` labels frame i (Self-Replay); pass an empty slice for none.
pub fn episode_from_observations(
    observations: &[Observation],
    kind: EpisodeKind,
    task: &str,
    waypoint: Option<u32>,
    fps: f32,
    stages: &[u32],
) -> Result<Episode, String> {
    let first = observations.first().ok_or("no observations")?;
    let (width, height) = (first.wrist_rgb.width, first.wrist_rgb.height);
    let mut frames = Vec::with_capacity(observations.len());
    for (i, o) in observations.iter().enumerate() {
        if o.wrist_rgb.encoding != ImageEncoding::Rgb8 {
            return Err(format!("observation {i}: wrist image must be RGB8"));
        }
        if (o.wrist_rgb.width, o.wrist_rgb.height) != (width, height) {
            return Err(format!("observation {i}: image size changed"));
        }
        let next = observations.get(i + 1).unwrap_or(o);
        let delta = relative_pose(&o.state.ee_pose, &next.state.ee_pose);
        let a = action_from_pose(&delta, next.state.gripper);
        let p = &o.state.ee_pose;
        let t = p.translation.vector;
        let q = p.rotation.quaternion();
        frames.push(Frame {
            rgb: o.wrist_rgb.data.clone(),
            wrench: o.state.wrench.to_array().map(|v| v as f32),
            ee_pose: [t.x, t.y, t.z, q.i, q.j, q.k, q.w].map(|v| v as f32),
            action: a.map(|v| v as f32),
            stage: stages.get(i).copied().unwrap_or(0),
            reached: false,
        });
    }
    Ok(Episode {
        index: 0,
        kind,
        task: task.into(),
        waypoint,
        width,
        height,
        fps,
        frames,
    })
}

/// The inverse of [`episode_from_observations`], for what was stored: observations with the
/// frames' poses, images and wrenches (f32 precision). What a frame does not keep comes back
/// as a stand-in: velocities zero, time `i / fps`, and the gripper of frame i from the action
/// of frame i − 1 (frame 0 takes its own action's), which is how the actions were made.
pub fn observations_from_episode(e: &Episode) -> Vec<Observation> {
    use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};
    let gripper = |a: f32| {
        if a >= 0.5 {
            Gripper::Close
        } else {
            Gripper::Open
        }
    };
    e.frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let p = f.ee_pose.map(f64::from);
            let q = UnitQuaternion::from_quaternion(Quaternion::new(p[6], p[3], p[4], p[5]));
            let w = f.wrench.map(f64::from);
            let g = gripper(e.frames[i.saturating_sub(1)].action[6]);
            Observation {
                state: RobotState {
                    ee_pose: crate::se3::Pose::from_parts(Translation3::new(p[0], p[1], p[2]), q),
                    linear_velocity: Vector3::zeros(),
                    angular_velocity: Vector3::zeros(),
                    gripper_width: 0.0,
                    gripper: g,
                    wrench: Wrench {
                        force: Vector3::new(w[0], w[1], w[2]),
                        torque: Vector3::new(w[3], w[4], w[5]),
                    },
                    time_s: i as f64 / f64::from(e.fps.max(1e-3)),
                    safety_stop: false,
                },
                wrist_rgb: Image {
                    width: e.width,
                    height: e.height,
                    encoding: ImageEncoding::Rgb8,
                    data: f.rgb.clone(),
                },
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::test_episode;

    #[test]
    fn validation_names_the_problem() {
        assert_eq!(validate_episodes(&[]), Err(DatasetError::Empty));
        let a = test_episode(0, 3, 8);
        let b = test_episode(1, 2, 16);
        assert!(matches!(
            validate_episodes(&[a.clone(), b]),
            Err(DatasetError::MismatchedImageSize { episode: 1, .. })
        ));
        let mut c = a.clone();
        c.frames[2].action[4] = f32::NAN;
        let err = validate_episodes(&[c]).unwrap_err();
        assert!(err.to_string().contains("action is not finite"), "{err}");
        let mut d = a.clone();
        d.frames[1].rgb.pop();
        assert!(matches!(
            validate_episodes(&[d]),
            Err(DatasetError::BadImage { frame: 1, .. })
        ));
        assert_eq!(validate_episodes(&[a]), Ok((8, 8)));
    }

    #[test]
    fn stats_are_per_component() {
        let s = Stats::of([[1.0f32, 10.0], [3.0, 10.0]].into_iter());
        assert_eq!(s.mean, vec![2.0, 10.0]);
        assert_eq!(s.std, vec![1.0, 0.0]);
        assert_eq!(s.min, vec![1.0, 10.0]);
        assert_eq!(s.max, vec![3.0, 10.0]);
    }
    #[test]
    fn stored_episodes_come_back_as_the_observations_they_were_made_from() {
        use nalgebra::{Translation3, UnitQuaternion};
        let obs: Vec<Observation> = (0..4)
            .map(|i| {
                let t = i as f64;
                Observation {
                    state: RobotState {
                        ee_pose: crate::se3::Pose::from_parts(
                            Translation3::new(0.4 + 0.01 * t, 0.02 * t, 0.2 - 0.005 * t),
                            UnitQuaternion::from_euler_angles(3.1, 0.02 * t, -0.01 * t),
                        ),
                        linear_velocity: nalgebra::Vector3::zeros(),
                        angular_velocity: nalgebra::Vector3::zeros(),
                        gripper_width: 0.0,
                        gripper: if i >= 2 {
                            Gripper::Close
                        } else {
                            Gripper::Open
                        },
                        wrench: Wrench::default(),
                        time_s: 0.1 * t,
                        safety_stop: false,
                    },
                    wrist_rgb: Image {
                        width: 2,
                        height: 1,
                        encoding: ImageEncoding::Rgb8,
                        data: vec![i as u8; 6],
                    },
                }
            })
            .collect();
        let e = episode_from_observations(&obs, EpisodeKind::Demo, "t", None, 10.0, &[]).unwrap();
        let back = observations_from_episode(&e);
        let again =
            episode_from_observations(&back, EpisodeKind::Demo, "t", None, 10.0, &[]).unwrap();
        for (a, b) in e.frames.iter().zip(&again.frames) {
            assert_eq!(a.rgb, b.rgb);
            for c in 0..7 {
                assert!(
                    (a.action[c] - b.action[c]).abs() < 1e-5,
                    "{:?} vs {:?}",
                    a.action,
                    b.action
                );
            }
        }
        let grippers: Vec<_> = back.iter().map(|o| o.state.gripper).collect();
        assert_eq!(
            grippers,
            obs.iter().map(|o| o.state.gripper).collect::<Vec<_>>()
        );
    }
}

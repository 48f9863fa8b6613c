//! MILES' self-supervised data collection (seed `miles-supplementary.txt`, MILES Algorithms
//! 1–5), written over the [`Robot`] and [`Perception`] traits so it reads like the pseudocode
//! and runs unchanged against the simulator, a real arm, or the in-memory robot of the tests.
//! Algorithm 6 (fusing the trajectories with the demonstration) is [`super::fuse`].

use std::ops::Range;

use nalgebra::Vector3;
use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::demonstration::Demonstration;
use crate::interfaces::{InterfaceError, MotionOutcome, Perception, Robot};
use crate::robot::{Image, Observation, Workspace};
use crate::se3::{self, Pose, SamplingRange, pose_error, relative_pose, sample_pose_within};
use crate::vision::PatchSimilarity;

/// Every parameter of collection, with the paper's defaults (official code values in comments).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct CollectionConfig {
    /// Z, augmentation trajectories per waypoint.
    pub trajectories_per_waypoint: usize,
    /// Where augmentation trajectories start: ±4 cm, ±4° (official code: 2 cm, 2°).
    pub range: SamplingRange,
    /// θ of Algorithm 5.
    pub theta: f64,
    /// Reachability (Algorithm 3): the controller's precision, per axis and in rotation (the
    /// orchestrator raises it to the robot's own settling tolerance, from `GetInfo`).
    pub reach_position_m: f64,
    pub reach_rotation_rad: f64,
    /// Recording rate of augmentation trajectories.
    pub record_hz: f64,
    /// Speed of the recorded return to the waypoint, m/s and rad/s.
    pub linear_speed: f64,
    pub angular_speed: f64,
    /// Speed of unrecorded moves (out to the sampled pose, along the demo, replays).
    pub move_speed: f64,
    /// Waypoints taken from the demonstration (evenly subsampled, gripper changes kept).
    pub max_waypoints: usize,
    pub seed: u64,
    /// The arm's workspace, as the robot reports it (not a setting): sampled starts are drawn
    /// inside it, since a start the arm refuses teaches nothing.
    #[serde(skip)]
    pub workspace: Option<Workspace>,
}

impl Default for CollectionConfig {
    fn default() -> Self {
        Self {
            trajectories_per_waypoint: 10,
            range: SamplingRange::default(),
            theta: 0.94,
            reach_position_m: 0.001,
            reach_rotation_rad: 0.5f64.to_radians(),
            record_hz: 10.0,
            linear_speed: 0.04,
            angular_speed: 0.4,
            move_speed: 0.05,
            max_waypoints: 100,
            seed: 0,
            workspace: None,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum CollectError {
    #[error("robot: {0}")]
    Robot(InterfaceError),
    #[error("perception: {0}")]
    Perception(InterfaceError),
    #[error("{0}")]
    Invalid(String),
    #[error("the arm could not get back onto the demonstration at waypoint {k}: {outcome:?}")]
    Lost { k: usize, outcome: MotionOutcome },
}

/// One augmentation trajectory τ_k: observations from the sampled pose back to w_k.
#[derive(Debug, Clone)]
pub struct AugmentationTrajectory {
    pub waypoint: usize,
    pub observations: Vec<Observation>,
    pub similarity: PatchSimilarity,
}

/// What collection reports as it goes.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum CollectionEvent {
    Waypoint {
        k: usize,
        n: usize,
    },
    Kept {
        k: usize,
        j: usize,
        frames: usize,
        similarity: f64,
    },
    Unreachable {
        k: usize,
        j: usize,
        error_mm: f64,
        error_deg: f64,
        outcome: String,
    },
    Returned {
        k: usize,
    },
    Disturbed {
        k: usize,
        similarity: Option<f64>,
        peak_force_n: Option<f64>,
    },
    Finished {
        r: usize,
        kept: usize,
        unreachable: usize,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectionOutcome {
    /// R: the waypoint where collection stopped (N − 1 when it ran to the end).
    pub r: usize,
    pub disturbed: bool,
    pub kept: usize,
    pub unreachable: usize,
}

/// How a sampled trajectory ended.
pub enum TrajectoryEnd {
    /// Back at (or near) w_k, with the recorded observations (the last one at the end pose).
    Returned(Vec<Observation>),
    /// The measured force exceeded the safety limit: treated as a disturbance (B.3.1).
    ForceLimit { peak_force_n: f64 },
}

fn robot<T>(r: Result<T, InterfaceError>) -> Result<T, CollectError> {
    r.map_err(CollectError::Robot)
}

/// Algorithm 2: sample a pose within ±range of w_k, move there, and move back to w_k along a
/// straight line, one control period at a time, recording an observation per period (actions
/// are later inferred as the relative EE poses between consecutive observations; the gripper
/// stays as in the demonstration).
pub async fn sample_trajectory<R: Robot>(
    robot_: &mut R,
    demo: &Demonstration,
    k: usize,
    cfg: &CollectionConfig,
    rng: &mut impl Rng,
) -> Result<TrajectoryEnd, CollectError> {
    let w_k = demo.waypoints[k];
    let g = demo.grippers[k];
    let start = sample_start_pose(&w_k, cfg, rng);
    let out = robot(robot_.move_to(start, g, cfg.move_speed).await)?;
    if out.outcome == MotionOutcome::ForceLimit {
        return Ok(TrajectoryEnd::ForceLimit {
            peak_force_n: out.peak_force_n,
        });
    }
    let mut obs = vec![robot(robot_.observe().await)?];
    let from = obs[0].state.ee_pose;
    let err = pose_error(&from, &w_k);
    let dt = 1.0 / cfg.record_hz;
    let steps = ((err.translation_m / (cfg.linear_speed * dt))
        .max(err.rotation_rad / (cfg.angular_speed * dt))
        .ceil() as usize)
        .max(1);
    for i in 1..=steps {
        let setpoint = se3::interpolate(&from, &w_k, i as f64 / steps as f64);
        let here = obs.last().expect("one observation").state.ee_pose;
        let (out, o) = robot(
            robot_
                .apply_action(relative_pose(&here, &setpoint), g, dt)
                .await,
        )?;
        if out.outcome == MotionOutcome::ForceLimit {
            return Ok(TrajectoryEnd::ForceLimit {
                peak_force_n: out.peak_force_n,
            });
        }
        obs.push(o);
    }
    // Let the controller settle on w_k; the recorded end is where it settles.
    let out = robot(robot_.move_to(w_k, g, cfg.linear_speed).await)?;
    if out.outcome == MotionOutcome::ForceLimit {
        return Ok(TrajectoryEnd::ForceLimit {
            peak_force_n: out.peak_force_n,
        });
    }
    let last = robot(robot_.observe().await)?;
    if let Some(prev) = obs.last_mut()
        && pose_error(&prev.state.ee_pose, &last.state.ee_pose).translation_m < 1e-4
    {
        *prev = last;
    } else {
        obs.push(last);
    }
    Ok(TrajectoryEnd::Returned(obs))
}

/// Algorithm 2's start: a pose within ±range of w_k, inside the arm's workspace when it is
/// known (redrawn until inside, up to 100 draws; then moved onto the box).
pub fn sample_start_pose(w_k: &Pose, cfg: &CollectionConfig, rng: &mut impl Rng) -> Pose {
    let Some(ws) = &cfg.workspace else {
        return sample_pose_within(w_k, &cfg.range, rng);
    };
    let mut p = sample_pose_within(w_k, &cfg.range, rng);
    for _ in 1..100 {
        if ws.contains(&p.translation.vector) {
            return p;
        }
        p = sample_pose_within(w_k, &cfg.range, rng);
    }
    let t = &mut p.translation.vector;
    *t = t.sup(&ws.min).inf(&ws.max);
    p
}

/// Algorithm 3: the achieved pose equals w_k within the controller's precision.
pub fn check_reachability(achieved: &Pose, w_k: &Pose, cfg: &CollectionConfig) -> bool {
    pose_error(achieved, w_k).within(cfg.reach_position_m, cfg.reach_rotation_rad)
}

/// Algorithm 4: go to w_0 and replay the demonstration up to waypoint k (through each
/// waypoint in order, with its gripper state).
pub async fn return_to_demo_waypoint<R: Robot>(
    robot_: &mut R,
    demo: &Demonstration,
    k: usize,
    cfg: &CollectionConfig,
) -> Result<(), CollectError> {
    // Back out of a jam the way it came in first: straight up 2 cm from where the arm is.
    let here = robot(robot_.observe().await)?.state.ee_pose;
    let mut up = here;
    up.translation.vector += Vector3::new(0.0, 0.0, 0.02);
    robot(robot_.move_to(up, demo.grippers[0], cfg.move_speed).await)?;
    for t in 0..=k {
        let out = robot(
            robot_
                .move_to(demo.waypoints[t], demo.grippers[t], cfg.move_speed)
                .await,
        )?;
        if matches!(
            out.outcome,
            MotionOutcome::ForceLimit | MotionOutcome::WorkspaceLimit | MotionOutcome::Stopped
        ) {
            return Err(CollectError::Lost {
                k: t,
                outcome: out.outcome,
            });
        }
    }
    Ok(())
}

/// Algorithm 5: DINO patch similarity of the live wrist image to the demo's image at w_k;
/// disturbed when the mean is below θ.
pub async fn check_env_disturbance<P: Perception>(
    perception: &mut P,
    demo: &Demonstration,
    k: usize,
    live: &Image,
    theta: f64,
) -> Result<(bool, PatchSimilarity), CollectError> {
    let mut sim = perception
        .similarity(&demo.reference_id(k), live)
        .await
        .map_err(CollectError::Perception)?;
    sim.threshold = theta;
    Ok((sim.disturbed(), sim))
}

/// Where collection puts what it produces: progress events, and each kept trajectory the
/// moment it is made (so a crash loses at most the one in flight).
pub trait CollectionSink {
    fn event(&mut self, event: CollectionEvent);
    fn keep(&mut self, trajectory: AugmentationTrajectory) -> Result<(), CollectError>;
}

/// Algorithm 1 (collection part): for each waypoint of `waypoints` (all of them from the one
/// to start or resume at, or one segment of the demonstration when several simulators share the
/// work), Z augmentation trajectories, each kept only when reachable and undisturbed; an
/// unreachable one returns to the demo and moves on; a disturbance (or a force over the limit)
/// stops collection at R = k. The arm first returns to the demo at the range's start by replay.
pub async fn collect_augmentations<R: Robot, P: Perception>(
    robot_: &mut R,
    perception: &mut P,
    demo: &Demonstration,
    cfg: &CollectionConfig,
    waypoints: Range<usize>,
    rng: &mut impl Rng,
    sink: &mut impl CollectionSink,
) -> Result<CollectionOutcome, CollectError> {
    let n = demo.len();
    if n < 2 {
        return Err(CollectError::Invalid(
            "a demonstration needs at least two waypoints".into(),
        ));
    }
    let Range { start, end } = waypoints;
    if start >= end || end > n {
        return Err(CollectError::Invalid(format!(
            "waypoints {start}..{end} are not inside the demonstration's 0..{n}"
        )));
    }
    for k in start..end {
        perception
            .set_reference(&demo.reference_id(k), &demo.observations[k].wrist_rgb)
            .await
            .map_err(CollectError::Perception)?;
    }
    return_to_demo_waypoint(robot_, demo, start, cfg).await?;
    let (mut kept, mut unreachable) = (0, 0);
    let mut r = n - 1;
    let mut disturbed = false;
    'waypoints: for k in start..end {
        sink.event(CollectionEvent::Waypoint { k, n });
        let mut j = 0;
        while j < cfg.trajectories_per_waypoint {
            let obs = match sample_trajectory(robot_, demo, k, cfg, rng).await? {
                TrajectoryEnd::ForceLimit { peak_force_n } => {
                    sink.event(CollectionEvent::Disturbed {
                        k,
                        similarity: None,
                        peak_force_n: Some(peak_force_n),
                    });
                    r = k;
                    disturbed = true;
                    break 'waypoints;
                }
                TrajectoryEnd::Returned(obs) => obs,
            };
            let last = obs.last().expect("a trajectory has observations");
            if !check_reachability(&last.state.ee_pose, &demo.waypoints[k], cfg) {
                let e = pose_error(&last.state.ee_pose, &demo.waypoints[k]);
                sink.event(CollectionEvent::Unreachable {
                    k,
                    j,
                    error_mm: e.translation_m * 1e3,
                    error_deg: e.rotation_rad.to_degrees(),
                    outcome: "not at the waypoint".into(),
                });
                unreachable += 1;
                return_to_demo_waypoint(robot_, demo, k, cfg).await?;
                sink.event(CollectionEvent::Returned { k });
                break;
            }
            let (is_disturbed, sim) =
                check_env_disturbance(perception, demo, k, &last.wrist_rgb, cfg.theta).await?;
            if is_disturbed {
                sink.event(CollectionEvent::Disturbed {
                    k,
                    similarity: Some(sim.mean),
                    peak_force_n: None,
                });
                r = k;
                disturbed = true;
                break 'waypoints;
            }
            sink.event(CollectionEvent::Kept {
                k,
                j,
                frames: obs.len(),
                similarity: sim.mean,
            });
            sink.keep(AugmentationTrajectory {
                waypoint: k,
                observations: obs,
                similarity: sim,
            })?;
            kept += 1;
            j += 1;
        }
        // Follow the demonstration's progression: perform a_k (go to w_{k+1}).
        if k + 1 < n {
            let out = robot(
                robot_
                    .move_to(demo.waypoints[k + 1], demo.grippers[k + 1], cfg.move_speed)
                    .await,
            )?;
            if out.outcome == MotionOutcome::ForceLimit {
                sink.event(CollectionEvent::Disturbed {
                    k: k + 1,
                    similarity: None,
                    peak_force_n: Some(out.peak_force_n),
                });
                r = k + 1;
                disturbed = true;
                break;
            }
        }
    }
    sink.event(CollectionEvent::Finished {
        r,
        kept,
        unreachable,
    });
    Ok(CollectionOutcome {
        r,
        disturbed,
        kept,
        unreachable,
    })
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::dataset::{Episode, EpisodeKind};
    use crate::interfaces::MoveResult;
    use crate::miles::fuse::fuse_augmentations_with_demo;
    use crate::robot::{Gripper, ImageEncoding};
    use crate::testing::{ImageDino, block_on, observation, pose};

    #[test]
    fn sampled_starts_stay_inside_the_arms_workspace() {
        let w_k = pose(0.5, 0.0, 0.01); // 1 cm above the workspace's floor
        let ws = Workspace {
            min: Vector3::new(0.2, -0.6, 0.0),
            max: Vector3::new(0.9, 0.6, 0.6),
        };
        let mut cfg = CollectionConfig::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let below = (0..200)
            .filter(|_| sample_start_pose(&w_k, &cfg, &mut rng).translation.z < 0.0)
            .count();
        assert!(
            below > 50,
            "without a workspace, ±4 cm reaches below the floor"
        );
        cfg.workspace = Some(ws);
        for _ in 0..200 {
            let p = sample_start_pose(&w_k, &cfg, &mut rng);
            assert!(ws.contains(&p.translation.vector), "{p}");
            assert!(pose_error(&p, &w_k).translation_m <= 0.04 * 3f64.sqrt() + 1e-9);
        }
        // A waypoint outside the box (nothing within range is inside): clamped onto it.
        let p = sample_start_pose(&pose(0.5, 0.0, -0.2), &cfg, &mut rng);
        assert!(ws.contains(&p.translation.vector), "{p}");
    }

    /// A kinematic arm: reaches any target exactly, except `jam` (a waypoint it stops 3 mm short
    /// of unless it arrives from the previous demo waypoint), and trips the force limit when
    /// sent beyond `wall_x`. Touching beyond `bottle_x` knocks the bottle over (the scene
    /// changes, which the perception below sees).
    struct FakeArm {
        pose: Pose,
        gripper: Gripper,
        jam: Option<(Pose, Pose)>,
        wall_x: f64,
        bottle_x: f64,
        knocked: bool,
        moves: usize,
    }

    impl FakeArm {
        fn new() -> Self {
            Self {
                pose: pose(0.0, 0.0, 0.3),
                gripper: Gripper::Open,
                jam: None,
                wall_x: f64::INFINITY,
                bottle_x: f64::INFINITY,
                knocked: false,
                moves: 0,
            }
        }

        fn go(&mut self, target: Pose) -> MoveResult {
            self.moves += 1;
            if target.translation.x > self.wall_x {
                return MoveResult {
                    outcome: MotionOutcome::ForceLimit,
                    pose: self.pose,
                    peak_force_n: 80.0,
                };
            }
            let mut reached = target;
            if let Some((jam, from)) = self.jam
                && pose_error(&target, &jam).translation_m < 1e-9
                && pose_error(&self.pose, &from).translation_m > 1e-9
                && pose_error(&self.pose, &jam).translation_m > 1e-9
            {
                reached.translation.vector.z += 0.003;
            }
            self.pose = reached;
            if reached.translation.x > self.bottle_x {
                self.knocked = true;
            }
            MoveResult {
                outcome: MotionOutcome::Settled,
                pose: reached,
                peak_force_n: 1.0,
            }
        }

        fn obs(&self) -> Observation {
            let mut o = observation(self.pose, self.gripper);
            o.state.time_s = self.moves as f64;
            o.wrist_rgb = Image {
                width: 2,
                height: 2,
                encoding: ImageEncoding::Rgb8,
                data: vec![if self.knocked { 0 } else { 200 }; 12],
            };
            o
        }
    }

    impl Robot for FakeArm {
        async fn observe(&mut self) -> Result<Observation, InterfaceError> {
            Ok(self.obs())
        }
        async fn move_to(
            &mut self,
            target: Pose,
            gripper: Gripper,
            _speed: f64,
        ) -> Result<MoveResult, InterfaceError> {
            self.gripper = gripper;
            Ok(self.go(target))
        }
        async fn apply_action(
            &mut self,
            delta: Pose,
            gripper: Gripper,
            _duration_s: f64,
        ) -> Result<(MoveResult, Observation), InterfaceError> {
            self.gripper = gripper;
            let r = self.go(self.pose * delta);
            Ok((r, self.obs()))
        }
    }

    fn demo(arm: &mut FakeArm, n: usize) -> Demonstration {
        let frames: Vec<Observation> = (0..n)
            .map(|i| {
                arm.pose = pose(0.01 * i as f64, 0.0, 0.3 - 0.01 * i as f64);
                arm.gripper = if i >= n / 2 {
                    Gripper::Close
                } else {
                    Gripper::Open
                };
                arm.obs()
            })
            .collect();
        arm.pose = frames[0].state.ee_pose;
        Demonstration::from_observations("fake", frames, 100)
    }

    #[derive(Default)]
    struct Recorder {
        kept: Vec<AugmentationTrajectory>,
        events: Vec<CollectionEvent>,
    }

    impl CollectionSink for Recorder {
        fn event(&mut self, e: CollectionEvent) {
            self.events.push(e);
        }
        fn keep(&mut self, t: AugmentationTrajectory) -> Result<(), CollectError> {
            self.kept.push(t);
            Ok(())
        }
    }

    /// Algorithm 6 over what collection kept, at 10 Hz.
    fn fuse(kept: &[AugmentationTrajectory], r: usize, d: &Demonstration) -> Vec<Episode> {
        fuse_augmentations_with_demo(
            kept.iter().map(|t| (t.waypoint, t.observations.as_slice())),
            r,
            d,
            10.0,
        )
        .unwrap()
    }

    fn cfg() -> CollectionConfig {
        CollectionConfig {
            trajectories_per_waypoint: 3,
            ..Default::default()
        }
    }

    fn run(
        arm: &mut FakeArm,
        d: &Demonstration,
    ) -> (
        CollectionOutcome,
        Vec<AugmentationTrajectory>,
        Vec<CollectionEvent>,
    ) {
        let mut dino = ImageDino::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut sink = Recorder::default();
        let out = block_on(collect_augmentations(
            arm,
            &mut dino,
            d,
            &cfg(),
            0..d.len(),
            &mut rng,
            &mut sink,
        ))
        .unwrap();
        (out, sink.kept, sink.events)
    }

    #[test]
    fn undisturbed_collection_keeps_z_trajectories_per_waypoint() {
        let mut arm = FakeArm::new();
        let d = demo(&mut arm, 5);
        let (out, kept, _) = run(&mut arm, &d);
        assert_eq!(
            out,
            CollectionOutcome {
                r: 4,
                disturbed: false,
                kept: 15,
                unreachable: 0
            }
        );
        for t in &kept {
            let last = t.observations.last().unwrap();
            assert!(check_reachability(
                &last.state.ee_pose,
                &d.waypoints[t.waypoint],
                &cfg()
            ));
            // Out at up to ±4 cm, back in steps of at most 4 mm (4 cm/s at 10 Hz).
            assert!(t.observations.len() >= 2);
            for w in t.observations.windows(2) {
                let e = pose_error(&w[0].state.ee_pose, &w[1].state.ee_pose);
                assert!(e.translation_m <= 0.004 + 1e-9, "{e:?}");
            }
            // The gripper is the demonstration's at that waypoint.
            assert!(
                t.observations
                    .iter()
                    .all(|o| o.state.gripper == d.grippers[t.waypoint])
            );
        }
        let fused = fuse(&kept, out.r, &d);
        assert_eq!(fused.len(), 16);
        for (e, t) in fused.iter().zip(&kept) {
            // τ_k then the demo from w_{k+1} to w_R; the last action is "stay".
            assert_eq!(e.frames.len(), t.observations.len() + (out.r - t.waypoint));
            assert!(
                e.frames.last().unwrap().action[..6]
                    .iter()
                    .all(|a| *a == 0.0)
            );
        }
        assert_eq!(fused.last().unwrap().kind, EpisodeKind::Demo);
    }

    /// One segment of the demonstration (as a robot of a pool collects it): only its waypoints,
    /// reached by replay from w_0, and its last move into the next segment checked for force.
    #[test]
    fn a_segment_collects_only_its_waypoints() {
        let mut arm = FakeArm::new();
        let d = demo(&mut arm, 6);
        let mut sink = Recorder::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let out = block_on(collect_augmentations(
            &mut arm,
            &mut ImageDino::default(),
            &d,
            &cfg(),
            2..4,
            &mut rng,
            &mut sink,
        ))
        .unwrap();
        assert_eq!(out.kept, 6);
        assert!(!out.disturbed);
        let mut seen: Vec<usize> = sink.kept.iter().map(|t| t.waypoint).collect();
        seen.dedup();
        assert_eq!(seen, [2, 3]);
        // It ends at the next segment's first waypoint, as the demonstration goes on there.
        let at = block_on(arm.observe()).unwrap().state.ee_pose;
        assert!(check_reachability(&at, &d.waypoints[4], &cfg()));
        for bad in [4..4, 5..7] {
            let e = block_on(collect_augmentations(
                &mut arm,
                &mut ImageDino::default(),
                &d,
                &cfg(),
                bad,
                &mut rng,
                &mut sink,
            ));
            assert!(matches!(e, Err(CollectError::Invalid(_))), "{e:?}");
        }
    }

    #[test]
    fn an_unreachable_waypoint_returns_to_the_demo_and_moves_on() {
        let mut arm = FakeArm::new();
        let d = demo(&mut arm, 5);
        arm.jam = Some((d.waypoints[2], d.waypoints[1]));
        let (out, kept, events) = run(&mut arm, &d);
        assert_eq!(out.unreachable, 1);
        assert_eq!(
            out.kept, 12,
            "three waypoints × 3 + none at k = 2 … {events:?}"
        );
        assert!(kept.iter().all(|t| t.waypoint != 2));
        assert!(
            events
                .iter()
                .any(|e| matches!(e, CollectionEvent::Returned { k: 2 }))
        );
        assert_eq!(out.r, 4);
    }

    #[test]
    fn a_disturbance_stops_collection_at_r() {
        let mut arm = FakeArm::new();
        let d = demo(&mut arm, 6);
        // The bottle stands just past waypoint 3's x, within the ±4 cm sampling range.
        arm.bottle_x = d.waypoints[3].translation.x + 0.02;
        let (out, kept, events) = run(&mut arm, &d);
        assert!(out.disturbed);
        assert!(out.r <= 3, "{out:?}");
        assert!(kept.iter().all(|t| t.waypoint <= out.r));
        assert!(events.iter().any(
            |e| matches!(e, CollectionEvent::Disturbed { similarity: Some(s), .. } if *s < 0.94)
        ));
        let fused = fuse(&kept, out.r, &d);
        assert!(fused.iter().all(|e| e.frames.len() >= 2));
    }

    #[test]
    fn a_force_over_the_limit_is_a_disturbance() {
        let mut arm = FakeArm::new();
        let d = demo(&mut arm, 6);
        arm.wall_x = d.waypoints[4].translation.x + 0.01;
        let (out, _, events) = run(&mut arm, &d);
        assert!(out.disturbed && out.r <= 4, "{out:?}");
        assert!(events.iter().any(|e| matches!(
            e,
            CollectionEvent::Disturbed {
                peak_force_n: Some(_),
                ..
            }
        )));
    }

    #[test]
    fn demonstrations_are_subsampled_keeping_gripper_changes() {
        let mut arm = FakeArm::new();
        let frames: Vec<Observation> = (0..301)
            .map(|i| {
                arm.pose = pose(0.001 * i as f64, 0.0, 0.3);
                arm.gripper = if i >= 151 {
                    Gripper::Close
                } else {
                    Gripper::Open
                };
                arm.obs()
            })
            .collect();
        let d = Demonstration::from_observations("t", frames, 50);
        assert!(d.len() >= 50 && d.len() <= 52, "{}", d.len());
        assert_eq!(d.waypoints[0].translation.x, 0.0);
        assert!((d.waypoints[d.len() - 1].translation.x - 0.3).abs() < 1e-12);
        let change = d.grippers.windows(2).position(|g| g[0] != g[1]).unwrap();
        assert!((d.waypoints[change + 1].translation.x - 0.151).abs() < 1e-9);
        assert!((d.waypoints[change].translation.x - 0.150).abs() < 1e-9);
    }

    #[test]
    fn pauses_in_the_demonstration_do_not_become_waypoints() {
        // Approach (10 frames), stand still while the gripper closes (8 frames, the command
        // changing at the 3rd), lift (10 frames), then stand still at the end (5 frames).
        let mut arm = FakeArm::new();
        let mut frames = vec![];
        let mut push = |arm: &mut FakeArm, z: f64, g: Gripper| {
            arm.pose = pose(0.0, 0.0, z);
            arm.gripper = g;
            frames.push(arm.obs());
        };
        for i in 0..10 {
            push(&mut arm, 0.3 - 0.005 * i as f64, Gripper::Open);
        }
        for i in 0..8 {
            let g = if i >= 2 {
                Gripper::Close
            } else {
                Gripper::Open
            };
            push(&mut arm, 0.255 + 1e-5 * i as f64, g);
        }
        for i in 1..=10 {
            push(&mut arm, 0.255 + 0.005 * i as f64, Gripper::Close);
        }
        for _ in 0..5 {
            push(&mut arm, 0.305, Gripper::Close);
        }
        let d = Demonstration::from_observations("t", frames, 100);
        // 10 approach + the gripper change + 10 lift: no two consecutive waypoints share a pose
        // and a gripper state, so no demo action in the middle is the identity.
        assert_eq!(
            d.len(),
            21,
            "{:?}",
            d.waypoints
                .iter()
                .map(|w| w.translation.z)
                .collect::<Vec<_>>()
        );
        for k in 0..d.len() - 1 {
            let still = pose_error(&d.waypoints[k], &d.waypoints[k + 1]).translation_m < 3e-4;
            assert!(!still || d.grippers[k] != d.grippers[k + 1], "waypoint {k}");
        }
        assert_eq!(
            d.grippers.iter().filter(|g| **g == Gripper::Close).count(),
            11
        );
    }
}

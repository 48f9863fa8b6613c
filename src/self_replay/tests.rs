use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;

use super::*;
use crate::dataset::Episode;
use crate::interfaces::InterfaceError;
use crate::robot::{Gripper, Observation};
use crate::se3::{Pose, apply_relative, pose_error, relative_pose};
use crate::testing::{CountingDino, KinematicArm, block_on, observation, pose};

/// The default settings with K = `k` samples per stage.
fn with_samples(k: usize) -> SelfReplayConfig {
    let mut cfg = SelfReplayConfig::default();
    cfg.sampling.samples_per_stage = k;
    cfg
}

/// A collection against the tests' arm and "DINO", task "t".
fn collector<'a, P, S>(
    robot: &'a mut KinematicArm,
    perception: &'a mut P,
    cfg: &'a SelfReplayConfig,
    rng: &'a mut rand_chacha::ChaCha8Rng,
    sink: &'a mut S,
) -> Collector<'a, KinematicArm, P, rand_chacha::ChaCha8Rng, S> {
    Collector {
        robot,
        perception,
        task: "t",
        cfg,
        rng,
        sink,
    }
}

/// Self-Replay Algorithm 3 with no bottleneck images (no fine alignment), retries drawn by
/// the tests' generator.
fn solve<N: StageNetworks>(
    arm: &mut KinematicArm,
    nets: &mut N,
    stages: &[Stage],
    cfg: &SelfReplayConfig,
) -> SolveOutcome {
    block_on(solve_task(arm, nets, stages, &[], cfg, &mut rng())).unwrap()
}

/// The kinematic arm every test starts with: 30 cm above the origin, gripper open.
fn new_arm() -> KinematicArm {
    KinematicArm::at(pose(0.0, 0.0, 0.3))
}

fn obs_at(p: Pose, gripper: Gripper) -> Observation {
    observation(p, gripper)
}

#[derive(Default)]
struct Sink {
    episodes: Vec<Episode>,
    events: Vec<SelfReplayEvent>,
}

impl SelfReplaySink for Sink {
    fn event(&mut self, event: SelfReplayEvent) {
        self.events.push(event);
    }
    fn keep(&mut self, episode: Episode) -> Result<(), SelfReplayError> {
        self.episodes.push(episode);
        Ok(())
    }
}

/// A pick-and-place demo: approach the cube from 12 cm, close, lift, carry to the tray,
/// descend, open, lift. 1 cm per frame.
fn demo() -> Vec<Observation> {
    let mut frames = vec![];
    let mut push = |p: Pose, g: Gripper| frames.push(obs_at(p, g));
    for i in 0..=10 {
        push(pose(0.0, 0.0, 0.12 - 0.01 * i as f64), Gripper::Open);
    }
    push(pose(0.0, 0.0, 0.02), Gripper::Close); // frame 11: grasp
    push(pose(0.0, 0.0, 0.02), Gripper::Close); // a pause
    for i in 1..=8 {
        push(pose(0.0, 0.0, 0.02 + 0.01 * i as f64), Gripper::Close);
    }
    for i in 1..=10 {
        push(pose(0.02 * i as f64, 0.0, 0.10), Gripper::Close);
    }
    for i in 1..=7 {
        push(pose(0.2, 0.0, 0.10 - 0.01 * i as f64), Gripper::Close);
    }
    push(pose(0.2, 0.0, 0.03), Gripper::Open); // release
    for i in 1..=6 {
        push(pose(0.2, 0.0, 0.03 + 0.01 * i as f64), Gripper::Open);
    }
    frames
}

#[test]
fn stages_are_cut_at_gripper_events_with_bottlenecks_before_them() {
    let frames = demo();
    let stages = segment_demonstration(&frames, None, &SelfReplayConfig::default()).unwrap();
    assert_eq!(stages.len(), 2);
    // Stage 0: bottleneck 5 cm above the grasp (z = 0.07), interaction to 5 cm above it.
    let s0 = &stages[0];
    assert!((s0.bottleneck.translation.z - 0.07).abs() < 1e-9, "{s0:?}");
    // Its approach: from the demo's start down to the bottleneck.
    assert!((s0.approach[0].translation.z - 0.12).abs() < 1e-9);
    assert_eq!(s0.approach.last(), Some(&s0.bottleneck));
    assert_eq!(s0.gripper, Gripper::Open);
    let end0 = s0.interaction.last().unwrap().0;
    assert!((end0.translation.z - 0.07).abs() < 1e-9);
    // The pause is not in the interaction; the grasp is.
    assert_eq!(
        s0.interaction
            .iter()
            .filter(|(p, _)| (p.translation.z - 0.02).abs() < 1e-9)
            .count(),
        2
    );
    // Stage 1: carrying (gripper closed), bottleneck 5 cm above the release point; the
    // carry in free space is not part of any interaction (the policy learns it).
    let s1 = &stages[1];
    assert_eq!(s1.gripper, Gripper::Close);
    assert!((s1.bottleneck.translation.x - 0.2).abs() < 1e-9);
    assert!((s1.bottleneck.translation.z - 0.08).abs() < 1e-9, "{s1:?}");
    // Its approach starts where stage 0's interaction ended (the carry is in it).
    assert_eq!(s1.approach[0], end0);
    assert!(
        s1.approach
            .iter()
            .any(|p| (p.translation.x - 0.1).abs() < 1e-9)
    );
    assert_eq!(s1.end_frame, frames.len() - 1);
    assert!(s1.interaction.iter().any(|(_, g)| *g == Gripper::Open));
}

#[test]
fn explicit_marks_set_the_bottlenecks() {
    let frames = demo();
    let cfg = SelfReplayConfig::default();
    let stages = segment_demonstration(&frames, Some(&[3, 25]), &cfg).unwrap();
    assert_eq!(stages[0].bottleneck_frame, 3);
    assert_eq!(stages[1].bottleneck_frame, 25);
    assert!(stages[0].end_frame <= 25);
    assert!(segment_demonstration(&frames, Some(&[5, 5]), &cfg).is_err());
    assert!(segment_demonstration(&frames, Some(&[500]), &cfg).is_err());
    let no_events: Vec<Observation> = frames.iter().take(8).cloned().collect();
    assert!(segment_demonstration(&no_events, None, &cfg).is_err());
}

#[test]
fn sampled_states_stay_above_the_approach_less_the_allowance() {
    let frames = demo();
    let cfg = SelfReplayConfig::default();
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let lowest = |s: &Stage| {
        s.approach
            .iter()
            .map(|p| p.translation.vector.z)
            .fold(f64::INFINITY, f64::min)
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for stage in &stages {
        let z: Vec<f64> = (0..2000)
            .map(|_| sample_state(stage, &cfg, &mut rng).translation.vector.z)
            .collect();
        let min = z.iter().copied().fold(f64::INFINITY, f64::min);
        let max = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert!(
            min >= lowest(stage) - cfg.sampling.region_below_m - 1e-9,
            "{min}"
        );
        // Still the region's full reach upward, and down to the allowance.
        assert!(
            min < lowest(stage) - 0.8 * cfg.sampling.region_below_m,
            "{min}"
        );
        assert!(
            max > lowest(stage) + 0.8 * cfg.sampling.region.translation_m,
            "{max}"
        );
    }
    // The allowance at the region's size: the seed's symmetric region.
    let cfg = SelfReplayConfig {
        sampling: SamplingConfig {
            region_below_m: 1.0,
            ..cfg.sampling
        },
        ..cfg
    };
    let min = (0..2000)
        .map(|_| {
            sample_state(&stages[0], &cfg, &mut rng)
                .translation
                .vector
                .z
        })
        .fold(f64::INFINITY, f64::min);
    assert!(min < lowest(&stages[0]) - 0.8 * cfg.sampling.region.translation_m);
}

#[test]
fn the_optimal_action_is_clipped_and_straight() {
    let cfg = SelfReplayConfig::default();
    let a = compute_optimal_action(&pose(0.0, 0.0, 0.0), &pose(0.05, 0.0, 0.0), &cfg);
    assert!((a.translation.x - cfg.flight.max_step_m).abs() < 1e-12);
    let b = compute_optimal_action(&pose(0.0, 0.0, 0.0), &pose(0.002, 0.001, 0.0), &cfg);
    assert!((b.translation.vector - Vector3::new(0.002, 0.001, 0.0)).norm() < 1e-12);
}

#[test]
fn the_height_from_the_demo_replaces_the_networks_vertical_step_only() {
    let cfg = SelfReplayConfig::default();
    // The EE is turned upside down (as a gripper looking at the table is): the action's
    // EE-frame z points down in the world.
    let flipped = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let here = Pose::from_parts(Translation3::new(0.4, 0.0, 0.05), flipped);
    let action = Pose::from_parts(
        Translation3::new(0.002, 0.0, 0.004),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.01),
    );
    let bottleneck = pose(0.5, 0.1, 0.09);
    let held = hold_bottleneck_height(&here, &action, &bottleneck, &cfg);
    let (before, after) = (here * action, here * held);
    // Up by one clipped step toward 9 cm although the network said down by 4 mm.
    assert!((after.translation.z - (0.05 + cfg.flight.max_step_m)).abs() < 1e-12);
    assert!((after.translation.x - before.translation.x).abs() < 1e-12);
    assert!((after.translation.y - before.translation.y).abs() < 1e-12);
    assert!(after.rotation.angle_to(&before.rotation) < 1e-12);
    // At the bottleneck's height the vertical step vanishes.
    let level = Pose::from_parts(Translation3::new(0.4, 0.0, 0.09), flipped);
    let step = level * hold_bottleneck_height(&level, &action, &bottleneck, &cfg);
    assert!((step.translation.z - 0.09).abs() < 1e-12);
    // Above the bottleneck it goes down only once the horizontal motion is small.
    let high = Pose::from_parts(Translation3::new(0.4, 0.0, 0.14), flipped);
    let far = Pose::from_parts(
        Translation3::new(0.01, 0.0, 0.0),
        UnitQuaternion::identity(),
    );
    let step = high * hold_bottleneck_height(&high, &far, &bottleneck, &cfg);
    assert!((step.translation.z - 0.14).abs() < 1e-12);
    assert!((step.translation.x - 0.41).abs() < 1e-12);
    let near = Pose::from_parts(
        Translation3::new(0.003, 0.0, 0.0),
        UnitQuaternion::identity(),
    );
    let step = high * hold_bottleneck_height(&high, &near, &bottleneck, &cfg);
    assert!((step.translation.z - (0.14 - cfg.flight.max_step_m)).abs() < 1e-12);
    let always = SelfReplayConfig {
        test_time: TestTimeConfig {
            descend_within_m: 0.0,
            ..cfg.test_time.clone()
        },
        ..cfg.clone()
    };
    let step = high * hold_bottleneck_height(&high, &far, &bottleneck, &always);
    assert!((step.translation.z - (0.14 - cfg.flight.max_step_m)).abs() < 1e-12);
}

/// Plain Self-Replay of every stage on the in-memory arm, the scene never disturbed.
fn collect_in_calm_scene(
    stages: &[Stage],
    cfg: &SelfReplayConfig,
    seed: u64,
) -> (Vec<StageCollection>, KinematicArm, Sink, CountingDino) {
    let mut arm = new_arm();
    let mut sink = Sink::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut dino = CountingDino::calm();
    let out = block_on(
        collector(&mut arm, &mut dino, cfg, &mut rng, &mut sink)
            .collect_stages(stages, Resume::default()),
    )
    .unwrap();
    (out, arm, sink, dino)
}

#[test]
fn self_replay_flies_back_to_each_bottleneck_and_replays_interactions() {
    let frames = demo();
    let cfg = with_samples(5);
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let (out, arm, sink, dino) = collect_in_calm_scene(&stages, &cfg, 1);
    assert_eq!(out.len(), 2);
    // A reference per stage, a check after every flight.
    assert_eq!((dino.references, dino.checks), (2, 10));
    for (n, s) in out.iter().enumerate() {
        assert_eq!(s.trajectories, 5);
        assert_eq!(s.reached, 5, "stage {n}");
    }
    assert_eq!(sink.episodes.len(), 10);
    for e in &sink.episodes {
        let last = e.frames.last().unwrap();
        assert!(last.reached);
        // Once near enough, it stays so: the labels switch once, to true.
        let first = e.frames.iter().position(|f| f.reached).unwrap();
        assert!(e.frames[first..].iter().all(|f| f.reached));
        assert!(e.frames.iter().all(|f| f.stage == e.waypoint.unwrap()));
        // Every action moves at most one step.
        for f in &e.frames {
            let t = Vector3::new(f.action[0], f.action[1], f.action[2]).norm() as f64;
            assert!(t <= cfg.flight.max_step_m + 1e-6);
        }
    }
    // Stage 1 is collected carrying the object.
    assert!(
        sink.episodes
            .iter()
            .filter(|e| e.waypoint == Some(1))
            .all(|e| e.frames.iter().all(|f| f.action[6] == 1.0))
    );
    // The last interaction was replayed: the arm ends where the demo ends.
    let end = frames.last().unwrap().state.ee_pose;
    assert!(pose_error(&arm.pose, &end).translation_m < 1e-9);
    assert_eq!(arm.gripper, Gripper::Open);
}

#[test]
fn relocations_put_the_object_down_elsewhere_and_collect_the_stage_there_again() {
    let frames = demo();
    let cfg = SelfReplayConfig {
        sampling: SamplingConfig {
            samples_per_stage: 3,
            ..Default::default()
        },
        relocating: RelocationConfig {
            relocations: 2,
            ..Default::default()
        },
        ..SelfReplayConfig::default()
    };
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let grasp = picks_up(&stages[0]).expect("stage 0 picks the object up");
    assert_eq!(picks_up(&stages[1]), None, "stage 1 releases it");
    let (out, arm, sink, dino) = collect_in_calm_scene(&stages, &cfg, 3);
    // Stage 0 in the demo's scene and two more; stage 1 (a release) once.
    assert_eq!((out[0].relocated_scenes, out[0].trajectories), (2, 9));
    assert_eq!((out[1].relocated_scenes, out[1].trajectories), (0, 3));
    assert_eq!(dino.references, 4, "a reference image per scene");
    // Each release put the object down at the grasp's height, moved within the range.
    let demo_grasp = stages[0].interaction[grasp].0;
    assert_eq!(arm.releases.len(), 3, "two relocations and the final place");
    for r in &arm.releases[..2] {
        assert!((r.translation.z - demo_grasp.translation.z).abs() < 1e-9);
        let d = (r.translation.vector - demo_grasp.translation.vector).norm();
        assert!(d > 1e-4 && d <= cfg.relocating.relocation.translation_m * 2f64.sqrt() + 1e-9);
    }
    // The stage-0 flights of each scene end on that scene's bottleneck: three of them, all
    // at the demo's bottleneck height.
    let mut ends: Vec<Pose> = vec![];
    for e in sink.episodes.iter().filter(|e| e.waypoint == Some(0)) {
        let end = e.frames.last().unwrap();
        assert!(end.reached);
        let p = pose(
            f64::from(end.ee_pose[0]),
            f64::from(end.ee_pose[1]),
            f64::from(end.ee_pose[2]),
        );
        if !ends
            .iter()
            .any(|q| (q.translation.vector - p.translation.vector).norm() < 0.004)
        {
            ends.push(p);
        }
    }
    assert_eq!(ends.len(), 3, "{ends:?}");
    let height = stages[0].bottleneck.translation.z;
    assert!(
        ends.iter()
            .all(|p| (p.translation.z - height).abs() < 0.004)
    );
    let relocated = sink
        .events
        .iter()
        .filter(|e| matches!(e, SelfReplayEvent::Relocated { stage: 0, .. }))
        .count();
    assert_eq!(relocated, 2);
    // The task still ends as the demo does.
    let end = frames.last().unwrap().state.ee_pose;
    assert!(pose_error(&arm.pose, &end).translation_m < 1e-9);
}

/// Networks that know the truth: the stage from the gripper, the action toward the
/// bottleneck, "reached" from the distance. Solving must then replay both interactions.
struct Oracle {
    stages: Vec<Stage>,
    cfg: SelfReplayConfig,
}

impl StageNetworks for Oracle {
    async fn infer(&mut self, o: &Observation) -> Result<StageInference, InterfaceError> {
        let n = usize::from(o.state.gripper == Gripper::Close);
        let b = &self.stages[n].bottleneck;
        let p = &o.state.ee_pose;
        let mut probs = vec![0.0; self.stages.len()];
        probs[n] = 1.0;
        Ok(StageInference {
            stage_probabilities: probs,
            action: compute_optimal_action(p, b, &self.cfg),
            reached: f64::from(u8::from(bottleneck_reached(p, b, &self.cfg))),
        })
    }
}

#[test]
fn active_self_replay_records_where_the_networks_go_and_corrects_their_failures() {
    let frames = demo();
    let cfg = with_samples(3);
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    // Perfect networks: every flight is theirs and ends at the bottleneck.
    let mut arm = new_arm();
    let mut sink = Sink::default();
    let mut oracle = Oracle {
        stages: stages.clone(),
        cfg: cfg.clone(),
    };
    let out = block_on(
        collector(
            &mut arm,
            &mut CountingDino::calm(),
            &cfg,
            &mut rng,
            &mut sink,
        )
        .collect_stages_active(&mut oracle, &stages, Resume::default()),
    )
    .unwrap();
    assert!(out.iter().all(|s| s.network_reached == 3 && s.reached == 3));
    // Networks that stand still and say "reached" at once: each sample is a false
    // "reached", corrected by the optimal flight from where they stopped.
    struct Liar;
    impl StageNetworks for Liar {
        async fn infer(&mut self, _: &Observation) -> Result<StageInference, InterfaceError> {
            Ok(StageInference {
                stage_probabilities: vec![1.0, 0.0],
                action: Pose::identity(),
                reached: 1.0,
            })
        }
    }
    let mut sink = Sink::default();
    let out = block_on(
        collector(
            &mut arm,
            &mut CountingDino::calm(),
            &cfg,
            &mut rng,
            &mut sink,
        )
        .collect_stages_active(&mut Liar, &stages, Resume::default()),
    )
    .unwrap();
    assert!(out.iter().all(|s| s.network_false_reached == 3), "{out:?}");
    assert!(
        sink.episodes
            .iter()
            .all(|e| e.frames.last().unwrap().reached)
    );
}

#[test]
fn the_active_drive_stays_above_the_sampling_floor() {
    let frames = demo();
    let stages = segment_demonstration(&frames, None, &SelfReplayConfig::default()).unwrap();
    // Networks that dive 1 cm per step (in the world) and never say "reached".
    struct Diver;
    impl StageNetworks for Diver {
        async fn infer(&mut self, o: &Observation) -> Result<StageInference, InterfaceError> {
            let p = o.state.ee_pose;
            let mut down = p;
            down.translation.z -= 0.01;
            Ok(StageInference {
                stage_probabilities: vec![1.0, 0.0],
                action: relative_pose(&p, &down),
                reached: 0.0,
            })
        }
    }
    let lowest_drive = |active_floor: bool| {
        let cfg = SelfReplayConfig {
            sampling: SamplingConfig {
                active_floor,
                ..Default::default()
            },
            flight: FlightConfig {
                max_return_steps: 10,
                ..Default::default()
            },
            ..SelfReplayConfig::default()
        };
        let mut arm = new_arm();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let out = block_on(
            collector(
                &mut arm,
                &mut CountingDino::calm(),
                &cfg,
                &mut rng,
                &mut Sink::default(),
            )
            .active_self_replay(&mut Diver, &stages[0], 0..3),
        )
        .unwrap();
        assert_eq!(out.network_lost, 3, "{out:?}");
        let z = arm.moves.iter().chain(&arm.steps).map(|p| p.translation.z);
        (
            z.fold(f64::INFINITY, f64::min),
            sampling_floor(&stages[0], &cfg),
        )
    };
    let (lowest, floor) = lowest_drive(true);
    assert!((lowest - floor).abs() < 1e-9, "{lowest} vs floor {floor}");
    let (lowest, floor) = lowest_drive(false);
    assert!(lowest < floor - 0.02, "{lowest} vs floor {floor}");
    // Below the floor already: no jump up, the horizontal step and the turn kept.
    let at = pose(0.1, 0.2, 0.05);
    let step = relative_pose(
        &at,
        &Pose::from_parts(
            nalgebra::Translation3::new(0.105, 0.2, 0.03),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.02) * at.rotation,
        ),
    );
    let to = apply_relative(&at, &keep_above(&at, &step, 0.1));
    assert!((to.translation.z - 0.05).abs() < 1e-12 && (to.translation.x - 0.105).abs() < 1e-12);
    assert!((to.rotation.angle_to(&at.rotation) - 0.02).abs() < 1e-9);
}

/// Algorithm 2 from `from` in a scene nothing disturbs, with a fresh arm.
fn calm_round(
    stages: &[Stage],
    from: Resume,
    cfg: &SelfReplayConfig,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> (Vec<StageCollection>, Sink) {
    let mut sink = Sink::default();
    let out = block_on(
        collector(
            &mut new_arm(),
            &mut CountingDino::calm(),
            cfg,
            rng,
            &mut sink,
        )
        .collect_stages(stages, from),
    )
    .unwrap();
    (out, sink)
}

#[test]
fn a_disturbed_scene_drops_that_flight_and_stops_the_round_until_a_reset() {
    let frames = demo();
    let cfg = with_samples(5);
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let mut arm = new_arm();
    let mut sink = Sink::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    // The third flight of stage 0 knocks the object.
    let mut dino = CountingDino::knocked_after(2);
    let out = block_on(
        collector(&mut arm, &mut dino, &cfg, &mut rng, &mut sink)
            .collect_stages(&stages, Resume::default()),
    )
    .unwrap();
    assert_eq!(out.len(), 1, "no stage after the disturbance: {out:?}");
    assert_eq!(out[0].trajectories, 2);
    assert_eq!(out[0].disturbed, Some((2, 0.5)));
    let out_before_reset = out[0].clone();
    assert_eq!(sink.episodes.len(), 2);
    assert!(sink.events.iter().any(|e| matches!(
        e,
        SelfReplayEvent::Disturbed {
            stage: 0,
            sample: 2,
            ..
        }
    )));
    // Its interaction is not replayed from a scene the demonstration never showed.
    assert!(
        !sink
            .events
            .iter()
            .any(|e| matches!(e, SelfReplayEvent::InteractionReplayed { .. }))
    );
    // After a reset, collection goes on from the next stage: stage 0's interaction is
    // replayed to get there, only stage 1 is collected.
    let (out, sink) = calm_round(&stages, Resume::at_stage(1), &cfg, &mut rng);
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].trajectories, 5);
    assert!(sink.episodes.iter().all(|e| e.waypoint == Some(1)));
    assert!(
        sink.episodes
            .iter()
            .all(|e| e.frames.iter().all(|f| f.action[6] == 1.0)),
        "stage 1 is collected carrying the object"
    );
    // Or from the stopped stage's next sample: stage 0 draws samples 3 and 4 only (the
    // rest of its K = 5), replays its interaction, and stage 1 is collected in full.
    let from = Resume {
        stage: 0,
        sample: 3,
    };
    let (mut rest, sink) = calm_round(&stages, from, &cfg, &mut rng);
    assert_eq!(rest.len(), 2);
    assert_eq!((rest[0].trajectories, rest[1].trajectories), (2, 5));
    let samples: Vec<usize> = sink
        .events
        .iter()
        .filter_map(|e| match e {
            SelfReplayEvent::Trajectory {
                stage: 0, sample, ..
            } => Some(*sample),
            _ => None,
        })
        .collect();
    assert_eq!(samples, vec![3, 4]);
    let mut stage0 = out_before_reset.clone();
    stage0.resumed_with(rest.remove(0));
    assert_eq!(stage0.trajectories, 4);
    assert!(
        !stage0.stopped(),
        "the stage went on to its end: {stage0:?}"
    );
    assert_eq!(stage0.resumed, 1);
    // θ = 0: no check at all.
    let cfg = SelfReplayConfig { theta: 0.0, ..cfg };
    let mut dino = CountingDino::knocked_after(0);
    let out = block_on(
        collector(
            &mut new_arm(),
            &mut dino,
            &cfg,
            &mut rng,
            &mut Sink::default(),
        )
        .collect_stages(&stages, Resume::default()),
    )
    .unwrap();
    assert_eq!(out.len(), 2);
    assert_eq!((dino.references, dino.checks), (0, 0));
}

/// The oracle's action, but a stage head that always favours the last stage a little.
fn rng() -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(0)
}

/// An oracle whose stage head never sees the grasp: after every stage-0 interaction it
/// says stage 0 again, as after a missed grasp.
struct NeverHolds(Oracle);

impl StageNetworks for NeverHolds {
    async fn infer(&mut self, o: &Observation) -> Result<StageInference, InterfaceError> {
        let mut open = o.clone();
        open.state.gripper = Gripper::Open;
        self.0.infer(&open).await
    }
}

#[test]
fn a_stage_recognised_again_is_retried_from_a_fresh_start_state() {
    let frames = demo();
    let cfg = SelfReplayConfig {
        test_time: TestTimeConfig {
            max_steps: 200,
            ..Default::default()
        },
        ..SelfReplayConfig::default()
    };
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let run = |retry_from_sample: bool| {
        let cfg = SelfReplayConfig {
            test_time: TestTimeConfig {
                retry_from_sample,
                ..cfg.test_time.clone()
            },
            ..cfg.clone()
        };
        let mut nets = NeverHolds(Oracle {
            stages: stages.clone(),
            cfg: cfg.clone(),
        });
        let mut arm = new_arm();
        let out = solve(&mut arm, &mut nets, &stages, &cfg);
        (out, arm.moves)
    };
    let (out, _) = run(false);
    assert!(
        out.replayed.len() >= 2 && out.replayed.iter().all(|&s| s == 0),
        "{out:?}"
    );
    assert_eq!(out.retries, 0);
    let (out, moves) = run(true);
    assert!(
        out.replayed.len() >= 2 && out.replayed.iter().all(|&s| s == 0),
        "{out:?}"
    );
    // A fresh start before every attempt after the first, drawn by the stage's sampling:
    // the first retry goes where the first draw of the same generator lies.
    assert!(out.retries + 1 >= out.replayed.len() && out.retries <= out.replayed.len());
    let first = sample_state(&stages[0], &cfg, &mut rng());
    assert!(
        moves
            .iter()
            .any(|p| pose_error(p, &first).translation_m < 1e-12)
    );
}

struct SkipsAhead(Oracle);

impl StageNetworks for SkipsAhead {
    async fn infer(&mut self, o: &Observation) -> Result<StageInference, InterfaceError> {
        let mut inf = self.0.infer(o).await?;
        let k = inf.stage_probabilities.len();
        inf.stage_probabilities = vec![0.4 / (k - 1) as f64; k];
        inf.stage_probabilities[k - 1] = 0.6;
        Ok(inf)
    }
}

#[test]
fn the_recognised_stage_never_runs_ahead_of_the_interactions_replayed() {
    let frames = demo();
    let cfg = SelfReplayConfig::default();
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let oracle = || {
        SkipsAhead(Oracle {
            stages: stages.clone(),
            cfg: cfg.clone(),
        })
    };
    let out = solve(&mut new_arm(), &mut oracle(), &stages, &cfg);
    assert_eq!(out.replayed, vec![0, 1], "{out:?}");
    // The seed's plain argmax goes straight to the last stage's interaction.
    let plain = SelfReplayConfig {
        test_time: TestTimeConfig {
            stages_in_order: false,
            ..cfg.test_time.clone()
        },
        ..cfg.clone()
    };
    let out = solve(&mut new_arm(), &mut oracle(), &stages, &plain);
    assert_eq!(out.replayed, vec![1], "{out:?}");
}

#[test]
fn levelling_takes_the_bottlenecks_height_and_tilt_and_keeps_position_and_turn() {
    let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let bottleneck = Pose::from_parts(Translation3::new(0.5, 0.0, 0.1), down);
    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.2);
    let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.05);
    let current = Pose::from_parts(Translation3::new(0.51, 0.02, 0.13), down * turn * tilt);
    let level = crate::servo::level_to(&current, &bottleneck);
    assert!((level.translation.vector - Vector3::new(0.51, 0.02, 0.1)).norm() < 1e-12);
    // Its tool axis is the bottleneck's; the turn about it is the current one.
    let axis = |p: &Pose| p.rotation * Vector3::z();
    assert!((axis(&level) - axis(&bottleneck)).norm() < 1e-9);
    let rel = bottleneck.rotation.inverse() * level.rotation;
    assert!((rel.angle() - 0.2).abs() < 2e-3, "{}", rel.angle());
}

#[test]
fn solving_reaches_each_bottleneck_then_replays_its_interaction() {
    let frames = demo();
    let cfg = SelfReplayConfig::default();
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let mut arm = new_arm();
    arm.pose = pose(0.03, -0.02, 0.1);
    let mut nets = Oracle {
        stages: stages.clone(),
        cfg: cfg.clone(),
    };
    let out = solve(&mut arm, &mut nets, &stages, &cfg);
    assert!(out.completed, "{out:?}");
    assert_eq!(out.replayed, vec![0, 1]);
    assert!(out.aborted.is_none());
    for (start, stage) in out.interaction_starts.iter().zip(&stages) {
        assert!(bottleneck_reached(start, &stage.bottleneck, &cfg));
    }
    // A network that never says "reached" runs out of steps without replaying anything.
    struct Never;
    impl StageNetworks for Never {
        async fn infer(&mut self, _: &Observation) -> Result<StageInference, InterfaceError> {
            Ok(StageInference {
                stage_probabilities: vec![1.0, 0.0],
                action: Pose::identity(),
                reached: 0.0,
            })
        }
    }
    let cfg2 = SelfReplayConfig {
        test_time: TestTimeConfig {
            max_steps: 20,
            converged_steps: 0,
            height_from_demo: false,
            ..cfg.test_time.clone()
        },
        ..cfg.clone()
    };
    let out = solve(&mut arm, &mut Never, &stages, &cfg2);
    assert!(!out.completed);
    assert_eq!(out.steps, 20);
    assert!(out.replayed.is_empty());
    // With the convergence rule, a policy at rest for `converged_steps` starts the
    // interaction where it rests although the classifier never agrees.
    let cfg3 = SelfReplayConfig {
        test_time: TestTimeConfig {
            max_steps: 20,
            converged_steps: 15,
            height_from_demo: false,
            ..cfg.test_time
        },
        ..cfg
    };
    let resting = arm.pose;
    let out = solve(&mut arm, &mut Never, &stages, &cfg3);
    assert_eq!(out.replayed.first(), Some(&0), "{out:?}");
    assert_eq!(out.interaction_starts[0], resting);
}

#[test]
fn the_way_to_a_bottleneck_follows_the_demonstrations_corners() {
    let frames = demo();
    let stages = segment_demonstration(&frames, None, &SelfReplayConfig::default()).unwrap();
    // The carry: up from the pick's retreat, across, down to 5 cm above the release.
    let corners = stages[1].approach_corners(APPROACH_TOLERANCE_M);
    let at: Vec<[f64; 3]> = corners
        .iter()
        .map(|p| {
            let t = p.translation.vector;
            [t.x, t.y, t.z].map(|v| (v * 1e3).round() / 1e3)
        })
        .collect();
    assert_eq!(
        at,
        vec![
            [0.0, 0.0, 0.07],
            [0.0, 0.0, 0.1],
            [0.2, 0.0, 0.1],
            [0.2, 0.0, 0.08]
        ]
    );
    // From the pick's retreat, the arm goes around, not straight down-and-across.
    let mut arm = KinematicArm::at(corners[0]);
    arm.gripper = Gripper::Close;
    let m = block_on(go_to_bottleneck(&mut arm, &stages[1], 0.1)).unwrap();
    assert_eq!(arm.moves, corners);
    assert!(missed_bottleneck(&stages[1], &m).is_none());
    // From near the bottleneck (a flight's end) it is one move.
    let mut arm = KinematicArm::at(pose(0.21, 0.0, 0.09));
    block_on(go_to_bottleneck(&mut arm, &stages[1], 0.1)).unwrap();
    assert_eq!(arm.moves, vec![stages[1].bottleneck]);
}

/// The tests' arm with a wall at x = 0.15: a move beyond it stops where the arm is, on the
/// force limit (a carried object against a bin wall).
struct Walled(KinematicArm);

impl crate::interfaces::Robot for Walled {
    async fn observe(&mut self) -> Result<Observation, InterfaceError> {
        self.0.observe().await
    }
    async fn move_to(
        &mut self,
        target: Pose,
        gripper: Gripper,
        speed: f64,
    ) -> Result<crate::interfaces::MoveResult, InterfaceError> {
        if target.translation.x <= 0.15 {
            return self.0.move_to(target, gripper, speed).await;
        }
        Ok(crate::interfaces::MoveResult {
            outcome: crate::interfaces::MotionOutcome::ForceLimit,
            pose: self.0.pose,
            peak_force_n: 45.0,
        })
    }
    async fn apply_action(
        &mut self,
        delta: Pose,
        gripper: Gripper,
        duration_s: f64,
    ) -> Result<(crate::interfaces::MoveResult, Observation), InterfaceError> {
        self.0.apply_action(delta, gripper, duration_s).await
    }
}

#[test]
fn a_bottleneck_the_arm_cannot_get_to_gets_no_reference_and_no_flights() {
    let frames = demo();
    let cfg = with_samples(3);
    let stages = segment_demonstration(&frames, None, &cfg).unwrap();
    let mut arm = Walled(new_arm());
    let mut sink = Sink::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut dino = CountingDino::calm();
    let out = block_on(
        Collector {
            robot: &mut arm,
            perception: &mut dino,
            task: "t",
            cfg: &cfg,
            rng: &mut rng,
            sink: &mut sink,
        }
        .collect_stages(&stages, Resume::default()),
    )
    .unwrap();
    assert_eq!(out.len(), 2);
    assert_eq!(out[0].trajectories, 3);
    let why = out[1].bottleneck_missed.as_deref().expect("stage 1 missed");
    assert!(
        why.contains("ForceLimit") && why.contains("stage 1"),
        "{why}"
    );
    assert!(out[1].stopped());
    assert_eq!(out[1].trajectories, 0);
    // Only stage 0's reference was taken; no flight of stage 1 was checked.
    assert_eq!((dino.references, dino.checks), (1, 3));
}

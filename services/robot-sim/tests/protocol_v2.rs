//! Evaluation protocol version 2's scene variations, without gRPC: the starting grasp drawn per
//! seed, and distractors placed in the wrist camera's view, clear of the task's objects.

use miles_robot_sim::demo::run_demonstration;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::tasks::{ALL_TASKS, TaskKind};
use miles_robot_sim::world::{RobotConfig, Role};

#[test]
fn the_starting_grasp_varies_by_seed_within_its_range_and_the_demonstrator_still_succeeds() {
    let v = Variation {
        grasp: Variation::protocol_v2().grasp,
        ..Variation::default()
    };
    let mut offsets = Vec::new();
    for seed in [11000u64, 11001, 11002] {
        let mut ep = Episode::reset(TaskKind::UsbInsertion, seed, v, RobotConfig::default());
        let in_hand = ep.world.robot.gripper.held_in_tcp;
        let t = in_hand.translation.vector;
        let yaw = in_hand.rotation.scaled_axis().z;
        assert!(
            t.x.abs() <= 0.0015 + 1e-9 && t.y.abs() < 1e-6 && t.z.abs() < 1e-6,
            "{t:?}"
        );
        assert!(yaw.abs() <= 3f64.to_radians() + 1e-9, "{yaw}");
        offsets.push(t.x);
        // The tool sits in the hand as drawn: its body follows the hand at that offset.
        let tool = ep.scene.held.unwrap().0;
        let seen = ep.world.tcp_pose().inverse() * ep.world.object_pose(tool);
        assert!((seen.translation.vector - t).norm() < 1e-6);
        run_demonstration(&mut ep, 10.0, 64).unwrap();
        assert!(ep.evaluate().success, "seed {seed}: {:?}", ep.evaluate());
    }
    assert!(
        offsets.windows(2).all(|w| (w[0] - w[1]).abs() > 1e-5),
        "{offsets:?}"
    );
    // No range, the task's fixed grasp.
    let ep = Episode::reset(
        TaskKind::UsbInsertion,
        11000,
        Variation::default(),
        RobotConfig::default(),
    );
    assert!(ep.world.robot.gripper.held_in_tcp.translation.vector.norm() < 1e-9);
}

#[test]
fn distractors_in_view_are_seen_at_the_start_and_touch_nothing() {
    let (mut seen, mut placed, mut total) = (0, 0, 0);
    for task in ALL_TASKS {
        for seed in [11000u64, 11001] {
            let ep = Episode::reset(task, seed, Variation::protocol_v2(), RobotConfig::default());
            let name = task.info().name;
            let gt = ep.ground_truth();
            assert!(!gt.disturbed, "{name} {seed}: {}", gt.disturbance);
            let pixels = ep.pixels_in_view(128);
            for (i, o) in ep.world.objects.iter().enumerate() {
                if o.role != Role::Distractor {
                    continue;
                }
                placed += 1;
                seen += usize::from(pixels[i] >= 20);
            }
            total += 3;
        }
    }
    assert!(placed * 10 >= total * 9, "{placed} of {total} placed");
    // Placed in the view from the demonstration's start: nearly all of them in it (one may
    // hide behind a task object).
    assert!(seen * 10 >= placed * 8, "{seen} of {placed} in view");
}

#[test]
fn distractors_away_keep_protocol_v1_scenes() {
    let away = Variation {
        distractors: 2,
        ..Variation::default()
    };
    let ep = Episode::reset(TaskKind::OpenLid, 11000, away, RobotConfig::default());
    let main = ep.world.objects[1].rest_pose.translation.vector;
    let mut n = 0;
    for o in ep
        .world
        .objects
        .iter()
        .filter(|o| o.role == Role::Distractor)
    {
        let d = (o.rest_pose.translation.vector - main).xy().norm();
        assert!((0.16..0.24).contains(&d), "{d}");
        n += 1;
    }
    assert_eq!(n, 2);
}

//! Physics-level checks of the simulator, without gRPC: the controller, the wrist sensor,
//! reachability under contact, the demonstrators and determinism.

use miles::robot::{Gripper, ImageEncoding};
use miles::se3::{self, pose_from_xyz_rotvec};
use miles_robot_sim::demo::run_demonstration;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::motion::{Motion, MoveSpec, move_to, run_to_end};
use miles_robot_sim::tasks::{Task, TaskKind};
use miles_robot_sim::world::{Outcome, RobotConfig};
use nalgebra::{Isometry3, Translation3, Vector3};

fn episode(task: TaskKind, seed: u64) -> Episode {
    Episode::reset(task, seed, Variation::default(), RobotConfig::default())
}

#[test]
fn free_space_move_settles_within_tolerance() {
    let mut ep = episode(TaskKind::OpenLid, 1);
    let start = ep.world.tcp_pose();
    let target = start * pose_from_xyz_rotvec([0.03, -0.02, -0.02], [0.0, 0.05, 0.04]);
    let spec = MoveSpec::new(&ep.world, target);
    let m = Motion::move_to(&mut ep.world, &spec);
    let r = run_to_end(&mut ep.world, m);
    assert_eq!(r.outcome, Outcome::Settled, "{r:?}");
    let e = se3::pose_error(&ep.world.tcp_pose(), &target);
    assert!(
        e.max_axis_m < 1e-3 && e.rotation_rad < 0.5f64.to_radians(),
        "{e:?}"
    );
    assert!(r.peak_force_n < 1.0, "no contact in free space: {r:?}");
}

#[test]
fn pressing_on_the_table_is_felt_by_the_wrist_sensor() {
    let mut ep = episode(TaskKind::OpenLid, 2);
    // Well away from the box: press the open fingertips 2 cm into the table.
    let above = Isometry3::from_parts(
        Translation3::new(0.3, -0.25, 0.05),
        ep.world.tcp_pose().rotation,
    );
    move_to(&mut ep.world, above, 0.15);
    let into = Isometry3::from_parts(Translation3::new(0.3, -0.25, -0.005), above.rotation);
    let r = move_to(&mut ep.world, into, 0.15);
    assert_eq!(
        r.outcome,
        Outcome::Stalled,
        "the table stops the hand: {r:?}"
    );
    assert!(!r.settled);
    assert!(
        ep.world.tcp_pose().translation.z > -0.001,
        "fingers do not sink into the table"
    );
    // The controller pushes down with Kp * 5 mm = 10 N; the table pushes back up. In the tool
    // frame (z pointing down) that reaction is along -z.
    let w = ep.world.robot.wrench;
    let world_force = ep.world.tcp_pose().rotation * w.force;
    assert!(
        (world_force.z - 10.0).abs() < 2.0,
        "reaction {world_force:?}"
    );
    assert!(
        world_force.xy().norm() < 1.0,
        "no side force {world_force:?}"
    );
    assert!(w.force.z < -8.0, "tool-frame force {:?}", w.force);
}

#[test]
fn misaligned_insertion_is_unreachable() {
    let mut ep = episode(TaskKind::UsbInsertion, 3);
    let port = ep.world.object_pose(ep.scene.parts[0]);
    let top = (port * ep.scene.feature).translation.vector;
    // 3 mm off in y: the connector lands on the port's face.
    let r0 = ep.world.tcp_pose().rotation;
    let above = Isometry3::from_parts(
        Translation3::from(top + Vector3::new(0.0, 0.003, 0.025)),
        r0,
    );
    move_to(&mut ep.world, above, 0.15);
    let inserted = Isometry3::from_parts(
        Translation3::from(top + Vector3::new(0.0, 0.003, 0.015 - 0.01)),
        r0,
    );
    let r = move_to(&mut ep.world, inserted, 0.02);
    assert!(!r.settled, "{r:?}");
    assert!(
        matches!(
            r.outcome,
            Outcome::Stalled | Outcome::Timeout | Outcome::ForceLimit
        ),
        "{r:?}"
    );
    assert!(r.position_error_m > 0.005, "{r:?}");
    assert!(!ep.evaluate().success);
}

#[test]
fn every_demonstrator_succeeds() {
    let mut failures = Vec::new();
    for task in Task::all() {
        for seed in [1u64, 2, 3] {
            let mut ep = Episode::reset(task, seed, Variation::default(), RobotConfig::default());
            let name = task.info().name;
            match run_demonstration(&mut ep, 10.0, 64) {
                Ok(frames) => {
                    let gt = ep.ground_truth();
                    if !gt.evaluation.success {
                        failures.push(format!(
                            "{name} seed {seed}: not solved ({:?}), {} frames",
                            gt.evaluation,
                            frames.len()
                        ));
                    }
                    if gt.disturbed {
                        failures.push(format!(
                            "{name} seed {seed}: demo disturbed the scene: {}",
                            gt.disturbance
                        ));
                    }
                }
                Err(e) => failures.push(format!("{name} seed {seed}: {e}")),
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn same_seed_same_commands_same_observations() {
    let run = || {
        let mut ep = Episode::reset(
            TaskKind::KeyInsertTwist,
            11,
            Variation {
                camera_noise: 3.0,
                lighting: 0.5,
                wrench_noise: 0.1,
                ..Default::default()
            },
            RobotConfig::default(),
        );
        let mut digest = Vec::new();
        for i in 0..3 {
            let d = pose_from_xyz_rotvec([0.004 * i as f64, -0.003, 0.002], [0.0, 0.0, 0.02]);
            let m = Motion::action(&mut ep.world, &d, Some(Gripper::Close), 0.1);
            run_to_end(&mut ep.world, m);
            let o = ep.capture(64, ImageEncoding::Rgb8);
            digest.push((hash(&o.wrist_rgb.data), o.state.ee_pose, o.state.wrench));
        }
        digest
    };
    let (a, b) = (run(), run());
    assert_eq!(a.len(), 3);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.0, y.0, "images differ");
        assert_eq!(x.1, y.1, "poses differ");
        assert_eq!(x.2, y.2, "wrenches differ");
    }
}

fn hash(b: &[u8]) -> u64 {
    // FNV-1a: stable across runs and platforms.
    b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| {
        (h ^ x as u64).wrapping_mul(0x100_0000_01b3)
    })
}

#[test]
fn friction_while_dragging_opposes_the_motion() {
    let mut ep = episode(TaskKind::OpenLid, 2);
    let r = ep.world.tcp_pose().rotation;
    let at = |x: f64, z: f64| Isometry3::from_parts(Translation3::new(x, -0.25, z), r);
    move_to(&mut ep.world, at(0.3, 0.05), 0.15);
    move_to(&mut ep.world, at(0.3, -0.005), 0.05);
    let r = move_to(&mut ep.world, at(0.36, -0.005), 0.03);
    // Stiction holds the fingers a few millimetres short of the target: friction balances the spring.
    assert_eq!(r.outcome, Outcome::Stalled, "{r:?}");
    let f = ep.world.tcp_pose().rotation * ep.world.robot.wrench.force;
    assert!(
        f.x < -4.0 && f.x > -12.0,
        "friction opposes +x motion: {f:?}"
    );
    let normal = f.z;
    assert!(
        (f.x.abs() / normal - 0.8).abs() < 0.15,
        "Coulomb ratio {:.2}",
        f.x.abs() / normal
    );
}

#[test]
fn turning_the_key_is_felt_as_torque_about_the_tool_axis() {
    let mut ep = episode(TaskKind::KeyInsertTwist, 4);
    let mut run = miles_robot_sim::demo::DemoRun::new(&ep, 10.0, 64, ImageEncoding::Rgb8);
    let mut peak_tz: f64 = 0.0;
    while !run.is_finished() {
        run.tick(&mut ep).unwrap();
        peak_tz = peak_tz.max(ep.world.robot.wrench.torque.z.abs());
    }
    // The lock's spring resists with 0.08 Nm/rad: about 0.12 Nm at 90°.
    assert!(
        peak_tz > 0.08 && peak_tz < 2.0,
        "peak torque about tool z {peak_tz}"
    );
    assert!(ep.evaluate().success);
}

#[test]
fn an_impact_trips_the_force_limit_and_the_next_command_clears_it() {
    let mut ep = episode(TaskKind::OpenLid, 6);
    let r0 = ep.world.tcp_pose().rotation;
    let at = |z: f64| Isometry3::from_parts(Translation3::new(0.3, -0.25, z), r0);
    move_to(&mut ep.world, at(0.12), 0.15);
    // Slam into the table at 0.5 m/s.
    let r = move_to(&mut ep.world, at(-0.03), 0.5);
    assert_eq!(r.outcome, Outcome::ForceLimit, "{r:?}");
    assert!(r.peak_force_n > 50.0);
    assert!(ep.world.robot_state().safety_stop);
    let r = move_to(&mut ep.world, at(0.1), 0.1);
    assert_eq!(r.outcome, Outcome::Settled, "{r:?}");
    assert!(!ep.world.robot_state().safety_stop);
}

#[test]
fn a_marker_let_go_beside_the_bin_is_no_success() {
    let task = Task::from_name("marker_in_bin_i6").unwrap();
    let mut ep = Episode::reset(task, 1, Variation::default(), RobotConfig::default());
    // 12 cm to the side of the narrowest bin, then open the hand there and wait 1.5 s.
    let beside = Translation3::new(0.0, -0.12, 0.0) * ep.world.tcp_pose();
    assert_eq!(
        move_to(&mut ep.world, beside, 0.1).outcome,
        Outcome::Settled
    );
    let m = Motion::action(
        &mut ep.world,
        &Isometry3::identity(),
        Some(Gripper::Open),
        1.5,
    );
    run_to_end(&mut ep.world, m);
    // It was let go and fell to the table (its frame 2 cm under its top, 10 cm long).
    let marker = ep.world.object_pose(ep.scene.parts[1]).translation.vector;
    assert!(ep.world.robot.gripper.held.is_none());
    assert!(marker.z < 0.05, "{marker:?}");
    let e = ep.evaluate();
    assert!(!e.success && e.progress == 0.0, "{e:?}");
}

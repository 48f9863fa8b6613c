//! End-to-end tests of miles-sim over loopback gRPC: a real server on port 0, real tonic clients.

use std::time::Duration;

use miles::se3::{self, pose_from_xyz_rotvec};
use miles_proto::v1::{
    self, robot_control_client::RobotControlClient, sim_control_client::SimControlClient,
};
use miles_proto::{pose_from_pb, pose_to_pb};
use miles_robot_sim::{ServerConfig, serve};
use nalgebra::{Isometry3, Translation3, Vector3};
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tonic::Code;
use tonic::transport::Channel;

struct Sim {
    robot: RobotControlClient<Channel>,
    sim: SimControlClient<Channel>,
    channel: Channel,
    cancel: CancellationToken,
}

impl Drop for Sim {
    fn drop(&mut self) {
        self.cancel.cancel();
    }
}

async fn start() -> Sim {
    start_with(ServerConfig::default()).await
}

async fn start_with(config: ServerConfig) -> Sim {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let cancel = CancellationToken::new();
    tokio::spawn(serve(listener, config, Default::default(), cancel.clone()));
    let channel = Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let big = 32 * 1024 * 1024;
    Sim {
        robot: RobotControlClient::new(channel.clone()).max_decoding_message_size(big),
        sim: SimControlClient::new(channel.clone()).max_decoding_message_size(big),
        channel,
        cancel,
    }
}

fn img(size: u32, encoding: v1::ImageEncoding) -> Option<v1::ImageRequest> {
    Some(v1::ImageRequest {
        size,
        encoding: encoding as i32,
    })
}

async fn reset(s: &mut Sim, task: &str, seed: u64) -> v1::ResetResponse {
    s.sim
        .reset(v1::ResetRequest {
            task: task.into(),
            seed,
            variation: None,
        })
        .await
        .unwrap()
        .into_inner()
}

async fn state(s: &mut Sim) -> v1::RobotState {
    s.robot
        .get_state(v1::GetStateRequest {})
        .await
        .unwrap()
        .into_inner()
}

/// One `ApplyAction` of `delta` for the default period, with the next observation at `size`².
async fn apply_observed(s: &mut Sim, delta: &se3::Pose, size: u32) -> v1::ApplyActionResponse {
    s.robot
        .apply_action(v1::ApplyActionRequest {
            delta: Some(pose_to_pb(delta)),
            observe: img(size, v1::ImageEncoding::Rgb8),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
}

/// A `MoveTo` to `target` at `speed` on a second client, running while the test goes on.
fn spawn_move(
    s: &Sim,
    target: se3::Pose,
    speed: f64,
) -> tokio::task::JoinHandle<Result<tonic::Response<v1::MoveToResponse>, tonic::Status>> {
    let mut robot = s.robot.clone();
    tokio::spawn(async move {
        robot
            .move_to(v1::MoveToRequest {
                target: Some(pose_to_pb(&target)),
                max_linear_speed: speed,
                ..Default::default()
            })
            .await
    })
}

fn ee_pose(state: &v1::RobotState) -> se3::Pose {
    pose_from_pb("ee_pose", state.ee_pose.as_ref()).unwrap()
}

async fn move_to(s: &mut Sim, target: se3::Pose, speed: f64) -> v1::MoveToResponse {
    s.robot
        .move_to(v1::MoveToRequest {
            target: Some(pose_to_pb(&target)),
            max_linear_speed: speed,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_info_and_state() {
    let mut s = start().await;
    let mut health = tonic_health::pb::health_client::HealthClient::new(s.channel.clone());
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "miles.v1.RobotControl".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    let info = s
        .robot
        .get_info(v1::GetInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.image_sizes, vec![64, 128, 224]);
    assert_eq!(info.max_force_n, 50.0);
    assert_eq!(info.max_torque_nm, 20.0);
    assert!((info.control_period_s - 0.1).abs() < 1e-12);

    let st = state(&mut s).await;
    let q = st.ee_pose.as_ref().unwrap().orientation.as_ref().unwrap();
    let norm = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
    assert!((norm - 1.0).abs() < 1e-9);
    // usb_insertion starts holding the stick.
    assert_eq!(st.gripper_command, v1::GripperCommand::Close as i32);
    assert!((st.gripper_width - 0.008).abs() < 1e-6);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn capture_with_depth_is_pixel_aligned_rgbd() {
    let mut s = start().await;
    let o = s
        .robot
        .capture(v1::CaptureRequest {
            image: img(64, v1::ImageEncoding::Rgb8),
            depth: true,
        })
        .await
        .unwrap()
        .into_inner();
    let d = miles_proto::depth_from_pb(o.wrist_depth.as_ref().expect("depth asked for")).unwrap();
    assert_eq!((d.width, d.height, d.metres.len()), (64, 64, 64 * 64));
    // The wrist camera looks down at the table from a few tens of centimetres; the fingers
    // are nearer.
    let centre = d.metres[32 * 64 + 32];
    assert!((0.1..0.6).contains(&centre), "{centre}");
    let returns = d.metres.iter().filter(|&&m| m > 0.0).count();
    assert!(returns > 64 * 64 * 9 / 10, "{returns} pixels with depth");
    let far = d.metres.iter().cloned().fold(0.0f32, f32::max);
    let near = d
        .metres
        .iter()
        .cloned()
        .filter(|&m| m > 0.0)
        .fold(1.0f32, f32::min);
    assert!(
        far - near > 0.05,
        "depth varies across the view: {near}..{far}"
    );
    // Not asked for: not sent.
    let plain = s
        .robot
        .capture(v1::CaptureRequest {
            image: img(64, v1::ImageEncoding::Rgb8),
            depth: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(plain.wrist_depth.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn capture_every_size_and_encoding() {
    let mut s = start().await;
    for size in [64u32, 128, 224] {
        let o = s
            .robot
            .capture(v1::CaptureRequest {
                image: img(size, v1::ImageEncoding::Rgb8),
                depth: false,
            })
            .await
            .unwrap()
            .into_inner();
        let im = o.wrist_rgb.unwrap();
        assert_eq!((im.width, im.height), (size, size));
        assert_eq!(im.data.len(), (size * size * 3) as usize);
        // A real scene, not a flat image: many distinct colours.
        let mut colours: Vec<&[u8]> = im.data.chunks(3).collect();
        colours.sort();
        colours.dedup();
        assert!(
            colours.len() > 200,
            "{size}: only {} colours",
            colours.len()
        );
        assert!(o.state.is_some());
    }
    let png = s
        .robot
        .capture(v1::CaptureRequest {
            image: img(0, v1::ImageEncoding::Png),
            depth: false,
        })
        .await
        .unwrap()
        .into_inner()
        .wrist_rgb
        .unwrap();
    assert_eq!(png.width, 128, "0 means the default size");
    assert_eq!(&png.data[..8], b"\x89PNG\r\n\x1a\n");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn move_to_and_relative_action() {
    let mut s = start().await;
    reset(&mut s, "open_lid", 4).await;
    let st = state(&mut s).await;
    let start = ee_pose(&st);
    let target = start * pose_from_xyz_rotvec([0.02, 0.01, -0.03], [0.0, 0.0, 0.1]);
    let r = move_to(&mut s, target, 0.0).await;
    assert!(r.settled, "{r:?}");
    assert_eq!(r.outcome, v1::MotionOutcome::Settled as i32);
    let e = se3::pose_error(&ee_pose(r.state.as_ref().unwrap()), &target);
    assert!(
        e.max_axis_m <= 1e-3 && e.rotation_rad <= 0.5f64.to_radians(),
        "{e:?}"
    );

    // One relative action, in the end-effector frame: +1 cm along the tool's z is 1 cm down.
    let before = ee_pose(r.state.as_ref().unwrap());
    let delta = pose_from_xyz_rotvec([0.0, 0.0, 0.01], [0.0, 0.0, 0.0]);
    let mut after = before;
    for _ in 0..3 {
        let a = s
            .robot
            .apply_action(v1::ApplyActionRequest {
                delta: Some(pose_to_pb(&pose_from_xyz_rotvec([0.0; 3], [0.0; 3]))),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        after = ee_pose(a.state.as_ref().unwrap());
    }
    assert!(
        se3::pose_error(&after, &before).translation_m < 1e-3,
        "identity actions hold still"
    );
    let a = apply_observed(&mut s, &delta, 64).await;
    assert_eq!(a.outcome, v1::MotionOutcome::PeriodElapsed as i32);
    assert_eq!(a.observation.unwrap().wrist_rgb.unwrap().width, 64);
    // Let the controller finish tracking, then compare with the commanded displacement.
    let a = s
        .robot
        .apply_action(v1::ApplyActionRequest {
            delta: Some(pose_to_pb(&pose_from_xyz_rotvec([0.0; 3], [0.0; 3]))),
            duration_s: 0.3,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let moved = ee_pose(a.state.as_ref().unwrap());
    let dz = before.translation.z - moved.translation.z;
    assert!((dz - 0.01).abs() < 1e-3, "moved {dz} m down");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_observations_at_a_rate() {
    let mut s = start().await;
    let mut stream = s
        .robot
        .stream_observations(v1::StreamObservationsRequest {
            rate_hz: 20.0,
            image: img(64, v1::ImageEncoding::Rgb8),
            max_frames: 5,
        })
        .await
        .unwrap()
        .into_inner();
    let mut n = 0;
    let t = std::time::Instant::now();
    while let Some(o) = tokio::time::timeout(Duration::from_secs(5), stream.next())
        .await
        .unwrap()
    {
        let o = o.unwrap();
        assert_eq!(o.wrist_rgb.unwrap().width, 64);
        n += 1;
    }
    assert_eq!(n, 5);
    // Idle robot: frames come at the wall-clock rate (4 intervals of 50 ms).
    assert!(
        t.elapsed() >= Duration::from_millis(150),
        "{:?}",
        t.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_while_moving_and_stop() {
    let mut s = start().await;
    reset(&mut s, "open_lid", 5).await;
    let st = state(&mut s).await;
    let far = ee_pose(&st) * pose_from_xyz_rotvec([0.0, 0.0, -0.15], [0.0; 3]);
    // About 90 s of robot time: far longer than this test takes, even though the
    // simulator runs faster than real time.
    let slow = spawn_move(&s, far, 0.003);
    tokio::time::sleep(Duration::from_millis(20)).await;
    // A second motion while one runs is refused.
    let busy = s
        .robot
        .move_to(v1::MoveToRequest {
            target: Some(pose_to_pb(&ee_pose(&st))),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(busy.code(), Code::FailedPrecondition, "{busy:?}");
    // Captures are answered while the arm moves.
    s.robot
        .capture(v1::CaptureRequest {
            image: img(64, v1::ImageEncoding::Rgb8),
            depth: false,
        })
        .await
        .unwrap();
    let stop = s.robot.stop(v1::StopRequest {}).await.unwrap().into_inner();
    assert!(stop.interrupted);
    let r = slow.await.unwrap().unwrap().into_inner();
    assert_eq!(r.outcome, v1::MotionOutcome::Stopped as i32);
    assert!(!r.settled);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_task_demonstrator_succeeds_over_grpc() {
    let mut s = start().await;
    let tasks = s
        .sim
        .list_tasks(v1::ListTasksRequest {})
        .await
        .unwrap()
        .into_inner()
        .tasks;
    assert!(tasks.len() >= 8);
    let multi_stage = tasks
        .iter()
        .filter(|t| t.stages.len() >= 2 && !t.starts_grasped)
        .count();
    assert!(multi_stage >= 2);
    for t in &tasks {
        for seed in [21u64, 22] {
            let r = reset(&mut s, &t.name, seed).await;
            assert_eq!(r.task.as_ref().unwrap().name, t.name);
            let mut frames = s
                .sim
                .run_demonstrator(v1::RunDemonstratorRequest {
                    record_hz: 10.0,
                    image: img(64, v1::ImageEncoding::Rgb8),
                })
                .await
                .unwrap()
                .into_inner();
            let (mut n, mut stage_starts, mut last_stage) = (0, 0, 0);
            while let Some(f) = frames.next().await {
                let f = f.unwrap_or_else(|e| panic!("{} seed {seed}: {e}", t.name));
                n += 1;
                stage_starts += u32::from(f.stage_start);
                last_stage = f.stage;
            }
            assert!(n >= 20, "{}: only {n} frames", t.name);
            assert_eq!(stage_starts as usize, t.stages.len(), "{}", t.name);
            assert_eq!(last_stage as usize, t.stages.len() - 1);
            let gt = s
                .sim
                .get_ground_truth(v1::GetGroundTruthRequest {})
                .await
                .unwrap()
                .into_inner();
            assert!(gt.success, "{} seed {seed} not solved: {gt:?}", t.name);
            assert!(!gt.disturbed, "{} seed {seed}: {}", t.name, gt.disturbance);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn misaligned_insertion_ends_unreachable() {
    let mut s = start().await;
    reset(&mut s, "usb_insertion", 9).await;
    let gt = s
        .sim
        .get_ground_truth(v1::GetGroundTruthRequest {})
        .await
        .unwrap()
        .into_inner();
    let port = gt.objects.iter().find(|o| o.name == "usb_port").unwrap();
    let port = pose_from_pb("port", port.pose.as_ref()).unwrap();
    let st = state(&mut s).await;
    let rot = ee_pose(&st).rotation;
    let top = port.translation.vector + Vector3::new(0.0, 0.0, 0.045);
    let offset = port.rotation * Vector3::new(0.0, 0.0035, 0.0);
    let above = Isometry3::from_parts(
        Translation3::from(top + offset + Vector3::new(0.0, 0.0, 0.03)),
        rot,
    );
    assert!(move_to(&mut s, above, 0.0).await.settled);
    let inserted = Isometry3::from_parts(
        Translation3::from(top + offset + Vector3::new(0.0, 0.0, 0.015 - 0.01)),
        rot,
    );
    let r = move_to(&mut s, inserted, 0.02).await;
    assert!(!r.settled, "{r:?}");
    assert!(
        [
            v1::MotionOutcome::Stalled as i32,
            v1::MotionOutcome::Timeout as i32,
            v1::MotionOutcome::ForceLimit as i32
        ]
        .contains(&r.outcome),
        "{r:?}"
    );
    assert!(r.position_error_m > 0.005);
    assert!(r.peak_force_n > 5.0, "the contact is felt: {r:?}");
    let gt = s
        .sim
        .get_ground_truth(v1::GetGroundTruthRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(!gt.success);
}

fn fnv(b: &[u8]) -> u64 {
    b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| {
        (h ^ x as u64).wrapping_mul(0x100_0000_01b3)
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn same_seed_same_commands_same_observations() {
    let mut s = start().await;
    let run = async |s: &mut Sim| {
        s.sim
            .reset(v1::ResetRequest {
                task: "plug_in_socket".into(),
                seed: 5,
                variation: Some(v1::Variation {
                    lighting: 0.7,
                    camera_noise: 2.0,
                    distractors: 2,
                    ..Default::default()
                }),
            })
            .await
            .unwrap();
        let mut hashes = Vec::new();
        for i in 0..4 {
            let d = pose_from_xyz_rotvec([0.003, -0.002 * i as f64, 0.004], [0.01, 0.0, 0.02]);
            let a = apply_observed(s, &d, 128).await;
            let o = a.observation.unwrap();
            let st = o.state.unwrap();
            hashes.push((
                fnv(&o.wrist_rgb.unwrap().data),
                format!("{:?}", st.ee_pose),
                format!("{:?}", st.wrench),
            ));
        }
        hashes
    };
    let a = run(&mut s).await;
    let b = run(&mut s).await;
    assert_eq!(a, b);
    // And the observations do change with the commands.
    assert_ne!(a[0].0, a[3].0);
}

/// The call was refused with `INVALID_ARGUMENT` and a message that mentions `needle`.
fn assert_invalid<T: std::fmt::Debug>(r: Result<T, tonic::Status>, needle: &str) {
    let e = r.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(
        e.message().contains(needle),
        "{:?} does not mention {needle:?}",
        e.message()
    );
}

/// A `MoveTo` to `target` with the rest of the request as given.
fn move_request(target: v1::Pose, rest: v1::MoveToRequest) -> v1::MoveToRequest {
    v1::MoveToRequest {
        target: Some(target),
        ..rest
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_moves_get_invalid_argument_with_a_useful_message() {
    let mut s = start().await;
    let good = state(&mut s).await.ee_pose.unwrap();
    let with = |edit: fn(&mut v1::Pose)| {
        let mut p = good;
        edit(&mut p);
        move_request(p, v1::MoveToRequest::default())
    };
    let nan = with(|p| p.position.as_mut().unwrap().x = f64::NAN);
    assert_invalid(s.robot.move_to(nan).await, "target.position.x");
    let sloppy = with(|p| {
        p.orientation = Some(v1::Quaternion {
            w: 1.0,
            x: 0.5,
            y: 0.0,
            z: 0.0,
        })
    });
    assert_invalid(s.robot.move_to(sloppy).await, "1.118034");
    let far = with(|p| p.position.as_mut().unwrap().z = 2.0);
    assert_invalid(s.robot.move_to(far).await, "outside the workspace");
    let missing = v1::MoveToRequest::default();
    assert_invalid(s.robot.move_to(missing).await, "target is missing");
    let gripper = v1::MoveToRequest {
        gripper: 9,
        ..Default::default()
    };
    assert_invalid(
        s.robot.move_to(move_request(good, gripper)).await,
        "GripperCommand",
    );
    let speed = v1::MoveToRequest {
        max_linear_speed: -1.0,
        ..Default::default()
    };
    assert_invalid(
        s.robot.move_to(move_request(good, speed)).await,
        "max_linear_speed",
    );
    // And the server is still fine.
    state(&mut s).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_captures_actions_resets_streams_and_renders_get_invalid_argument() {
    let mut s = start().await;
    let capture = v1::CaptureRequest {
        image: img(100, v1::ImageEncoding::Rgb8),
        depth: false,
    };
    assert_invalid(s.robot.capture(capture).await, "[64, 128, 224]");
    let action = v1::ApplyActionRequest {
        delta: Some(pose_to_pb(&pose_from_xyz_rotvec([0.2, 0.0, 0.0], [0.0; 3]))),
        ..Default::default()
    };
    assert_invalid(s.robot.apply_action(action).await, "per-step limit");
    let reset = v1::ResetRequest {
        task: "juggling".into(),
        seed: 0,
        variation: None,
    };
    // The message lists the known tasks.
    assert_invalid(s.sim.reset(reset).await, "usb_insertion");
    let stream = v1::StreamObservationsRequest {
        rate_hz: 0.0,
        image: None,
        max_frames: 1,
    };
    assert_invalid(s.robot.stream_observations(stream).await, "");
    let render = v1::RenderOverviewRequest {
        width: 5000,
        height: 10,
        encoding: 0,
    };
    assert_invalid(s.sim.render_overview(render).await, "");
    // And the server is still fine.
    state(&mut s).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overview_image() {
    let mut s = start().await;
    let im = s
        .sim
        .render_overview(v1::RenderOverviewRequest {
            width: 320,
            height: 240,
            encoding: 0,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((im.width, im.height), (320, 240));
    assert_eq!(im.encoding, v1::ImageEncoding::Png as i32);
    assert_eq!(&im.data[..4], b"\x89PNG");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn realtime_mode_paces_motions_to_the_wall_clock() {
    let mut s = start_with(ServerConfig {
        realtime: true,
        ..Default::default()
    })
    .await;
    reset(&mut s, "open_lid", 3).await;
    let st = state(&mut s).await;
    let target = ee_pose(&st) * pose_from_xyz_rotvec([0.0, 0.03, 0.0], [0.0; 3]);
    let t = std::time::Instant::now();
    let r = move_to(&mut s, target, 0.1).await;
    let wall = t.elapsed().as_secs_f64();
    assert!(r.settled, "{r:?}");
    assert!(r.duration_s > 0.4, "{r:?}");
    assert!(
        wall >= 0.9 * r.duration_s,
        "robot time {:.2} s took {wall:.2} s of wall time",
        r.duration_s
    );
    // Captures are still answered while a paced motion runs.
    let far = target * pose_from_xyz_rotvec([0.0, -0.03, 0.0], [0.0; 3]);
    let moving = spawn_move(&s, far, 0.05);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let t = std::time::Instant::now();
    s.robot
        .capture(v1::CaptureRequest {
            image: img(64, v1::ImageEncoding::Rgb8),
            depth: false,
        })
        .await
        .unwrap();
    assert!(
        t.elapsed() < Duration::from_millis(200),
        "capture waited for the motion"
    );
    assert!(moving.await.unwrap().unwrap().into_inner().settled);
}

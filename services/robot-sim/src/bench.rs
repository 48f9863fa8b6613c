//! `miles-sim bench`: the numbers the simulator is held to, printed as a table (and JSON).
//! Physics steps per second per task, wrist render time at 64²/128²/224², and the Capture
//! round trip over loopback gRPC at 128².

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use miles_proto::v1::{CaptureRequest, ImageRequest, robot_control_client::RobotControlClient};
use miles_robot_sim::camera;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::tasks::ALL_TASKS;
use miles_robot_sim::world::RobotConfig;
use miles_robot_sim::{ServerConfig, serve};
use tokio_util::sync::CancellationToken;

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

pub fn run(quick: bool, json: Option<PathBuf>) -> Result<()> {
    let mut report = serde_json::Map::new();
    println!("miles-sim bench ({} threads)", rayon::current_num_threads());
    report.insert("physics_steps_per_s".into(), physics(quick).into());
    report.insert("render_ms".into(), render(quick).into());
    report.insert("capture_128_rgb8_ms".into(), capture(quick)?);
    if let Some(path) = json {
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)?;
        println!("\nwrote {}", path.display());
    }
    Ok(())
}

/// Physics steps per second per task, the robot holding still in its scene.
fn physics(quick: bool) -> serde_json::Map<String, serde_json::Value> {
    println!("\nphysics (dt = 1/240 s, robot holding still in its scene)");
    println!("{:<18} {:>12}", "task", "steps/s");
    let steps = if quick { 480 } else { 4800 };
    let mut physics = serde_json::Map::new();
    for task in ALL_TASKS {
        let mut ep = Episode::reset(task, 1, Variation::default(), RobotConfig::default());
        let t = Instant::now();
        for _ in 0..steps {
            ep.world.step();
        }
        let rate = steps as f64 / t.elapsed().as_secs_f64();
        println!("{:<18} {:>12.0}", task.info().name, rate);
        physics.insert(task.info().name.into(), rate.into());
    }
    physics
}

/// Wrist render time at every size (usb_insertion, RGB8), p50 and p99.
fn render(quick: bool) -> serde_json::Map<String, serde_json::Value> {
    println!("\nwrist render (usb_insertion, RGB8)");
    println!("{:<8} {:>10} {:>10}", "size", "p50 ms", "p99 ms");
    let ep = Episode::reset(
        ALL_TASKS[0],
        1,
        Variation::default(),
        RobotConfig::default(),
    );
    let reps = if quick { 20 } else { 200 };
    let mut render = serde_json::Map::new();
    for size in camera::WRIST_SIZES {
        let cam = camera::wrist_camera(&ep.world, size);
        let mut times: Vec<f64> = (0..reps)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(camera::render(&ep.world, &cam));
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        let (p50, p99) = (percentile(&times, 0.5), percentile(&times, 0.99));
        println!("{:<8} {:>10.2} {:>10.2}", format!("{size}²"), p50, p99);
        render.insert(
            format!("{size}"),
            serde_json::json!({"p50_ms": p50, "p99_ms": p99}),
        );
    }
    render
}

/// The Capture round trip over loopback gRPC at 128², a fresh frame and a reused one.
fn capture(quick: bool) -> Result<serde_json::Value> {
    println!("\nCapture round trip over loopback gRPC (128², RGB8)");
    let rt = tokio::runtime::Runtime::new()?;
    let (fresh, repeat) = rt.block_on(capture_times(if quick { 100 } else { 1000 }))?;
    println!(
        "fresh frame (renders):   p50 {:.2} ms, p99 {:.2} ms",
        fresh.0, fresh.1
    );
    println!(
        "same step (frame reused): p50 {:.2} ms, p99 {:.2} ms",
        repeat.0, repeat.1
    );
    Ok(serde_json::json!({
        "fresh": {"p50": fresh.0, "p99": fresh.1},
        "same_step": {"p50": repeat.0, "p99": repeat.1},
    }))
}

/// `n` captures of a fresh frame and `n` of a reused one against a server of this process:
/// (p50, p99) in ms of each.
async fn capture_times(n: usize) -> Result<((f64, f64), (f64, f64))> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let cancel = CancellationToken::new();
    let server = tokio::spawn(serve(
        listener,
        ServerConfig::default(),
        Default::default(),
        cancel.clone(),
    ));
    let mut client = RobotControlClient::connect(format!("http://{addr}")).await?;
    let req = || CaptureRequest {
        image: Some(ImageRequest {
            size: 128,
            encoding: miles_proto::v1::ImageEncoding::Rgb8 as i32,
        }),
        depth: false,
    };
    for _ in 0..20 {
        client.capture(req()).await?;
    }
    // Repeated: the robot is idle, so the frame of this physics step is served again.
    let mut repeat = Vec::with_capacity(n);
    for _ in 0..n {
        let t = Instant::now();
        client.capture(req()).await?;
        repeat.push(t.elapsed().as_secs_f64() * 1e3);
    }
    // Fresh: a zero action between captures advances the world, so every capture renders.
    let mut control = RobotControlClient::connect(format!("http://{addr}")).await?;
    let identity = miles_proto::pose_to_pb(&miles::se3::Pose::identity());
    let mut fresh = Vec::with_capacity(n);
    for _ in 0..n {
        control
            .apply_action(miles_proto::v1::ApplyActionRequest {
                delta: Some(identity),
                duration_s: 1.0 / 240.0,
                ..Default::default()
            })
            .await?;
        let t = Instant::now();
        client.capture(req()).await?;
        fresh.push(t.elapsed().as_secs_f64() * 1e3);
    }
    cancel.cancel();
    let _ = server.await;
    fresh.sort_by(f64::total_cmp);
    repeat.sort_by(f64::total_cmp);
    Ok((
        (percentile(&fresh, 0.5), percentile(&fresh, 0.99)),
        (percentile(&repeat, 0.5), percentile(&repeat, 0.99)),
    ))
}

//! A bounded load test on loopback: `miles-sim` and `miles-perception` as real processes, N
//! clients (16) for S seconds (60), each with an observation stream open (5 Hz) and a loop of
//! `Capture` → `CheckDisturbance` against its own cached reference. Prints the latency
//! percentiles of each call, the errors, and each service's resident memory over the run
//! (after warm-up, peak, end): the figures of the README's load line.
//!
//! ```text
//! cargo build --release --bins
//! cargo run --release -p miles-e2e --example load -- --clients 16 --seconds 60
//! ```

use std::time::{Duration, Instant};

use miles_e2e::Service;

use miles_proto::client::ClientSecurity;
use miles_proto::v1::{
    self, perception_client::PerceptionClient, robot_control_client::RobotControlClient,
};
use tokio_stream::StreamExt;

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().expect("a number"))
        .unwrap_or(default)
}

#[derive(Default)]
struct Tally {
    capture_ms: Vec<f64>,
    check_ms: Vec<f64>,
    frames: u64,
    errors: Vec<String>,
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn image(size: u32) -> Option<v1::ImageRequest> {
    Some(v1::ImageRequest {
        size,
        encoding: v1::ImageEncoding::Rgb8 as i32,
    })
}

/// One client: a 5 Hz stream, and Capture → CheckDisturbance until `until`.
async fn client(n: u64, sim: String, perception: String, until: Instant) -> Tally {
    let security = ClientSecurity::default();
    let mut robot = RobotControlClient::new(security.connect(&sim).await.unwrap());
    let mut dino = PerceptionClient::new(security.connect(&perception).await.unwrap());
    let mut t = Tally::default();
    let reference = robot
        .capture(v1::CaptureRequest {
            image: image(128),
            depth: false,
        })
        .await
        .unwrap()
        .into_inner()
        .wrist_rgb;
    let id = format!("load-{n}");
    dino.set_reference(v1::SetReferenceRequest {
        id: id.clone(),
        image: reference,
    })
    .await
    .unwrap();
    let mut stream = robot
        .stream_observations(v1::StreamObservationsRequest {
            rate_hz: 5.0,
            image: image(64),
            max_frames: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let frames = tokio::spawn(async move {
        let mut n = 0u64;
        while let Ok(Some(Ok(_))) = tokio::time::timeout_at(until.into(), stream.next()).await {
            n += 1;
        }
        n
    });
    while Instant::now() < until {
        let t0 = Instant::now();
        let o = match robot
            .capture(v1::CaptureRequest {
                image: image(128),
                depth: false,
            })
            .await
        {
            Ok(o) => o.into_inner(),
            Err(e) => {
                t.errors.push(format!("Capture: {e}"));
                continue;
            }
        };
        t.capture_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let t1 = Instant::now();
        let check = dino
            .check_disturbance(v1::CheckDisturbanceRequest {
                reference: Some(v1::check_disturbance_request::Reference::ReferenceId(
                    id.clone(),
                )),
                image: o.wrist_rgb,
                threshold: 0.0,
            })
            .await;
        match check {
            Ok(_) => t.check_ms.push(t1.elapsed().as_secs_f64() * 1e3),
            Err(e) => t.errors.push(format!("CheckDisturbance: {e}")),
        }
    }
    t.frames = frames.await.unwrap_or(0);
    t
}

#[tokio::main]
async fn main() {
    let clients = arg("--clients", 16);
    let seconds = arg("--seconds", 60);
    let sim = Service::start(
        "miles-sim",
        &["--listen", "127.0.0.1:0"],
        &[("RUST_LOG", "warn")],
        None,
    );
    let perception = Service::start(
        "miles-perception",
        &["--listen", "127.0.0.1:0"],
        &[("RUST_LOG", "warn")],
        None,
    );
    tokio::time::sleep(Duration::from_secs(1)).await;
    let start = Instant::now();
    let until = start + Duration::from_secs(seconds);
    let tasks: Vec<_> = (0..clients)
        .map(|n| tokio::spawn(client(n, sim.addr.clone(), perception.addr.clone(), until)))
        .collect();
    // Memory once the clients are warmed up (5 s in), its peak, and at the end.
    let mut samples: Vec<(f64, f64, f64)> = vec![];
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_secs(1)).await;
        samples.push((
            start.elapsed().as_secs_f64(),
            sim.rss_mib(),
            perception.rss_mib(),
        ));
    }
    let mut all = Tally::default();
    for t in tasks {
        let t = t.await.unwrap();
        all.capture_ms.extend(t.capture_ms);
        all.check_ms.extend(t.check_ms);
        all.frames += t.frames;
        all.errors.extend(t.errors);
    }
    let elapsed = start.elapsed().as_secs_f64();
    println!("load: {clients} clients for {seconds} s on loopback (miles-sim + miles-perception)");
    for (name, v) in [
        ("Capture 128²", &mut all.capture_ms),
        ("CheckDisturbance", &mut all.check_ms),
    ] {
        let n = v.len();
        println!(
            "  {name:<17} {n:>7} calls ({:.1}/s)  p50 {:.1} ms  p99 {:.1} ms  max {:.1} ms",
            n as f64 / elapsed,
            percentile(v, 0.5),
            percentile(v, 0.99),
            percentile(v, 1.0)
        );
    }
    println!(
        "  stream frames     {:>7} ({:.1}/s over {clients} streams at 5 Hz)",
        all.frames,
        all.frames as f64 / elapsed
    );
    println!("  errors            {:>7}", all.errors.len());
    for e in all.errors.iter().take(5) {
        println!("    {e}");
    }
    let warm = samples.iter().find(|s| s.0 >= 5.0).or(samples.first());
    let last = samples.last();
    if let (Some(w), Some(l)) = (warm, last) {
        let peak = |f: fn(&(f64, f64, f64)) -> f64| samples.iter().map(f).fold(0.0, f64::max);
        println!(
            "  RSS miles-sim        {:.0} MiB at 5 s, peak {:.0}, end {:.0}",
            w.1,
            peak(|s| s.1),
            l.1
        );
        println!(
            "  RSS miles-perception {:.0} MiB at 5 s, peak {:.0}, end {:.0}",
            w.2,
            peak(|s| s.2),
            l.2
        );
    }
}

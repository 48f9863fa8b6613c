//! Fault injection with real processes: `miles-sim`, `miles-perception` and
//! `miles-orchestrator` as the binaries cargo built, on loopback, every call carrying a bearer
//! token. During one collection the perception service is frozen (SIGSTOP) for a while, the
//! simulator is SIGKILLed and restarted on its port, then the daemon is SIGKILLed and
//! restarted on the same data directory. The job must still succeed, and the dataset must
//! hold exactly the trajectories the job reports, each readable.

use std::path::{Path, PathBuf};
use std::time::Duration;

use miles_e2e::{Service, bin};

use miles_proto::client::{ClientSecurity, Conn};
use miles_proto::v1::{self, orchestrator_client::OrchestratorClient};
use miles_store::DatasetStore;
use tokio_stream::StreamExt;

const TOKEN: &str = "fault-injection-token-0123456789";

/// A service with the token in its environment, its log under the test's root.
fn start(name: &str, args: &[&str], log: &Path) -> Service {
    Service::start(
        name,
        args,
        &[("MILES_TOKEN", TOKEN), ("RUST_LOG", "info")],
        Some(log),
    )
}

async fn client(addr: &str, token: Option<&str>) -> OrchestratorClient<Conn> {
    let security = ClientSecurity {
        token: token.map(String::from),
        ..Default::default()
    };
    for _ in 0..100 {
        if let Ok(c) = security.connect(addr).await {
            return OrchestratorClient::new(c);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("no daemon at {addr}");
}

async fn start_job(c: &mut OrchestratorClient<Conn>, kind: v1::JobKind) -> v1::Job {
    c.start_job(v1::StartJobRequest {
        kind: kind as i32,
        ..Default::default()
    })
    .await
    .unwrap()
    .into_inner()
}

/// Events of `id` from `from_seq` until the job ends, `stop` says so, or the stream breaks
/// (the daemon died): the events and whether the job ended.
async fn watch(
    c: &mut OrchestratorClient<Conn>,
    id: &str,
    from_seq: u64,
    mut stop: impl FnMut(&v1::JobEvent) -> bool,
) -> Vec<v1::JobEvent> {
    let mut s = c
        .watch_job(v1::WatchJobRequest {
            id: id.into(),
            from_seq,
        })
        .await
        .unwrap()
        .into_inner();
    let mut events = vec![];
    while let Ok(Some(Ok(e))) = tokio::time::timeout(Duration::from_secs(600), s.next()).await {
        let done = stop(&e);
        events.push(e);
        if done {
            break;
        }
    }
    events
}

/// A fresh scratch directory `<tmp>/<name>-<pid>` and its models directory, holding the
/// workspace's ONNX Runtime and DINO model (an empty policy registry).
fn scratch(name: &str) -> (PathBuf, PathBuf) {
    let root = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let models = root.join("models");
    std::fs::create_dir_all(&models).unwrap();
    let real = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.cache/models");
    for d in ["onnxruntime", "dino-int8-112-b8"] {
        std::os::unix::fs::symlink(real.join(d), models.join(d)).unwrap();
    }
    (root, models)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_collection_survives_a_frozen_perception_a_killed_simulator_and_a_killed_daemon() {
    let (root, models) = scratch("miles-faults");
    let defaults = root.join("defaults.json");
    let config = serde_json::json!({
        "collection": {"trajectories_per_waypoint": 2, "max_waypoints": 12},
        "reconnect": {"initial_backoff_s": 0.2, "max_backoff_s": 1.0, "attempts": 30},
    });
    std::fs::write(&defaults, config.to_string()).unwrap();
    let data = root.join("data");
    let log = |n: &str| root.join(format!("{n}.log"));

    let mut sim = start("miles-sim", &["--listen", "127.0.0.1:0"], &log("sim"));
    let models_s = models.to_string_lossy().to_string();
    let perception = start(
        "miles-perception",
        &["--listen", "127.0.0.1:0", "--models", &models_s],
        &log("perception"),
    );
    let trainer = bin("miles-trainer").to_string_lossy().to_string();
    let data_s = data.to_string_lossy().to_string();
    let defaults_s = defaults.to_string_lossy().to_string();
    let sim_addr = sim.addr.clone();
    let daemon_args = |listen: &str| -> Vec<String> {
        [
            "--listen",
            listen,
            "--robot",
            &sim_addr,
            "--perception",
            &perception.addr,
            "--data",
            &data_s,
            "--models",
            &models_s,
            "--trainer",
            &trainer,
            "--config",
            &defaults_s,
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let args = daemon_args("127.0.0.1:0");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut daemon = start("miles-orchestrator", &args, &log("daemon1"));

    // Without the token nothing is served.
    let mut anonymous = client(&daemon.addr, None).await;
    let e = anonymous
        .list_jobs(v1::ListJobsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated);

    let mut c = client(&daemon.addr, Some(TOKEN)).await;
    let demo = start_job(&mut c, v1::JobKind::Demo).await;
    watch(&mut c, &demo.id, 0, |_| false).await;
    let job = start_job(&mut c, v1::JobKind::Collect).await;

    // Waypoint 1: perception frozen for 3 s (calls wait; nothing is lost).
    // Waypoint 2: the simulator is killed and restarted on its port a second later.
    let mut events = watch(&mut c, &job.id, 0, |e| {
        e.kind == "waypoint" && e.current == 1
    })
    .await;
    perception.signal("-STOP");
    tokio::time::sleep(Duration::from_secs(3)).await;
    perception.signal("-CONT");
    let seq = events.last().unwrap().seq + 1;
    events.extend(
        watch(&mut c, &job.id, seq, |e| {
            e.kind == "waypoint" && e.current == 2
        })
        .await,
    );
    sim.kill();
    tokio::time::sleep(Duration::from_secs(1)).await;
    sim = start("miles-sim", &["--listen", &sim_addr], &log("sim2"));

    // Waypoint 4: the daemon is killed and a new one takes the same data directory and port.
    let seq = events.last().unwrap().seq + 1;
    events.extend(
        watch(&mut c, &job.id, seq, |e| {
            e.kind == "waypoint" && e.current == 4
        })
        .await,
    );
    daemon.kill();
    let daemon_addr = daemon.addr.clone();
    let args = daemon_args(&daemon_addr);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    daemon = start("miles-orchestrator", &args, &log("daemon2"));
    let mut c = client(&daemon.addr, Some(TOKEN)).await;
    events.extend(watch(&mut c, &job.id, 0, |_| false).await);

    let done = c
        .get_job(v1::GetJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let messages: Vec<String> = events
        .iter()
        .map(|e| format!("{}: {}", e.kind, e.message))
        .collect();
    assert_eq!(
        done.state,
        v1::JobState::Succeeded as i32,
        "{}\n{messages:#?}",
        done.error
    );
    assert!(
        messages
            .iter()
            .any(|m| m.contains("robot server restarted")),
        "the restarted simulator was noticed: {messages:#?}"
    );
    assert!(messages.iter().any(|m| m.starts_with("reconnecting")));
    // Exactly what the job reports, every episode readable.
    let result: serde_json::Value = serde_json::from_str(&done.result_json).unwrap();
    let kept = result["collection"]["outcome"]["kept"].as_u64().unwrap();
    let aug = DatasetStore::open_read_only(data.join("runs/usb_insertion/augmentations")).unwrap();
    assert_eq!(aug.episodes().len() as u64, kept);
    assert_eq!(aug.read_all().unwrap().len() as u64, kept);
    let waypoints: std::collections::BTreeSet<u32> =
        aug.episodes().iter().filter_map(|e| e.waypoint).collect();
    assert!(
        waypoints.contains(&0) && waypoints.iter().any(|&k| k >= 4),
        "{waypoints:?}"
    );
    drop(daemon);
    drop(sim);
    drop(perception);
    let _ = std::fs::remove_dir_all(&root);
}

/// Collection across two simulators (the demonstration in segments of 3) with the daemon
/// killed once the first segment is done: the new daemon resumes the unfinished segments, and
/// the store holds exactly what the job reports, every episode readable.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_collection_across_two_simulators_resumes_its_segments_after_a_killed_daemon() {
    let (root, models) = scratch("miles-faults-pool");
    let defaults = root.join("defaults.json");
    let config = serde_json::json!({
        "collection": {"trajectories_per_waypoint": 2, "max_waypoints": 12},
        "collection_segment_waypoints": 3,
    });
    std::fs::write(&defaults, config.to_string()).unwrap();
    let data = root.join("data");
    let log = |n: &str| root.join(format!("{n}.log"));
    let sims = [
        start("miles-sim", &["--listen", "127.0.0.1:0"], &log("sim0")),
        start("miles-sim", &["--listen", "127.0.0.1:0"], &log("sim1")),
    ];
    let models_s = models.to_string_lossy().to_string();
    let perception = start(
        "miles-perception",
        &["--listen", "127.0.0.1:0", "--models", &models_s],
        &log("perception"),
    );
    let trainer = bin("miles-trainer").to_string_lossy().to_string();
    let (data_s, defaults_s) = (
        data.to_string_lossy().to_string(),
        defaults.to_string_lossy().to_string(),
    );
    let daemon_args = |listen: &str| -> Vec<String> {
        let mut a = vec!["--listen", listen];
        for s in &sims {
            a.extend(["--robot", s.addr.as_str()]);
        }
        a.extend([
            "--perception",
            &perception.addr,
            "--data",
            &data_s,
            "--models",
            &models_s,
            "--trainer",
            &trainer,
            "--config",
            &defaults_s,
        ]);
        a.iter().map(|s| s.to_string()).collect()
    };
    let args = daemon_args("127.0.0.1:0");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut daemon = start("miles-orchestrator", &args, &log("daemon1"));
    let mut c = client(&daemon.addr, Some(TOKEN)).await;
    let demo = start_job(&mut c, v1::JobKind::Demo).await;
    watch(&mut c, &demo.id, 0, |_| false).await;
    let job = start_job(&mut c, v1::JobKind::Collect).await;
    let mut events = watch(&mut c, &job.id, 0, |e| e.kind == "segment").await;
    daemon.kill();
    let daemon_addr = daemon.addr.clone();
    let args = daemon_args(&daemon_addr);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    daemon = start("miles-orchestrator", &args, &log("daemon2"));
    let mut c = client(&daemon.addr, Some(TOKEN)).await;
    events.extend(watch(&mut c, &job.id, 0, |_| false).await);
    let done = c
        .get_job(v1::GetJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let messages: Vec<String> = events
        .iter()
        .map(|e| format!("{}: {}", e.kind, e.message))
        .collect();
    assert_eq!(
        done.state,
        v1::JobState::Succeeded as i32,
        "{}\n{messages:#?}",
        done.error
    );
    assert!(
        messages.iter().any(|m| m.contains("resuming collection")),
        "{messages:#?}"
    );
    let result: serde_json::Value = serde_json::from_str(&done.result_json).unwrap();
    let outcome = &result["collection"]["outcome"];
    let (kept, r) = (
        outcome["kept"].as_u64().unwrap(),
        outcome["r"].as_u64().unwrap(),
    );
    let aug = DatasetStore::open_read_only(data.join("runs/usb_insertion/augmentations")).unwrap();
    let up_to_r = aug
        .episodes()
        .iter()
        .filter(|e| e.waypoint.is_some_and(|k| u64::from(k) <= r))
        .count() as u64;
    assert_eq!(up_to_r, kept);
    assert_eq!(aug.read_all().unwrap().len(), aug.episodes().len());
    let progress: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data.join("runs/usb_insertion/collection-progress.json")).unwrap(),
    )
    .unwrap();
    let segments = progress["segments"].as_array().unwrap();
    assert_eq!(
        segments.len(),
        4,
        "12 waypoints in segments of 3: {progress}"
    );
    // Every segment up to R ran to its end (segments past R may have been skipped).
    for s in segments {
        if s["start"].as_u64().unwrap() <= r {
            assert_eq!(s["done"], true, "{progress}");
        }
    }
    drop(daemon);
    drop(sims);
    drop(perception);
    let _ = std::fs::remove_dir_all(&root);
}

/// Every binary names itself and its version (what an operator checks first, and what a bug
/// report needs), and exits 0 without starting anything.
#[test]
fn every_binary_answers_version() {
    for name in [
        "miles",
        "miles-sim",
        "miles-perception",
        "miles-trainer",
        "miles-orchestrator",
    ] {
        let out = std::process::Command::new(bin(name))
            .arg("--version")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{name} --version: {:?}", out.status);
        assert_eq!(
            text.trim(),
            format!("{name} {}", env!("CARGO_PKG_VERSION")),
            "{name} --version"
        );
    }
}

/// `--log-format json` writes one JSON object per log line (for a log collector).
#[test]
fn a_server_logs_json_lines_when_asked() {
    let log = std::env::temp_dir().join(format!("miles-json-log-{}.log", std::process::id()));
    let sim = Service::start("miles-sim", &["--log-format", "json"], &[], Some(&log));
    let read = || std::fs::read_to_string(&log).unwrap_or_default();
    for _ in 0..100 {
        if read().contains("miles-sim listening") {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(sim);
    let text = read();
    std::fs::remove_file(&log).ok();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l:?}: {e}")))
        .collect();
    assert!(!lines.is_empty(), "no log line");
    for l in &lines {
        assert!(
            l["level"].is_string() && l["fields"]["message"].is_string(),
            "{l}"
        );
    }
}

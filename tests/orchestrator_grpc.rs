//! The orchestrator daemon end to end over loopback gRPC, kept small: a real simulator, the
//! real DINO model on ONNX Runtime in the perception service, real training jobs of the
//! `miles-trainer` binary. A pipeline job from demonstration to evaluation watched through
//! `WatchJob`; bad requests; cancelling; a collection that survives a daemon restart and a
//! simulator restart under it; a small Self-Replay job on a two-stage task; the pipeline
//! recorded with Rerun and read back.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use miles_orchestrator::config::JobConfig;
use miles_orchestrator::recording::RerunTarget;
use miles_orchestrator::{DaemonConfig, serve};
use miles_perception::PerceptionConfig;
use miles_proto::client::{ClientSecurity, Conn};
use miles_proto::v1::{self, orchestrator_client::OrchestratorClient};
use miles_robot_sim::ServerConfig;
use miles_store::DatasetStore;
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;

fn real_models() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.cache/models")
}

/// The trainer binary cargo built for this workspace (target/<profile>/miles-trainer).
fn trainer() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let bin = exe
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("miles-trainer");
    assert!(
        bin.is_file(),
        "build the workspace first: {} missing",
        bin.display()
    );
    bin
}

/// A temp root with a models directory of its own (test policies stay out of the real
/// registry) sharing the ONNX Runtime library and the DINO model.
fn root(name: &str) -> (PathBuf, PathBuf) {
    let root = std::env::temp_dir().join(format!("miles-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let models = root.join("models");
    std::fs::create_dir_all(&models).unwrap();
    for d in ["onnxruntime", "dino-int8-112-b8"] {
        std::os::unix::fs::symlink(real_models().join(d), models.join(d)).unwrap();
    }
    (root, models)
}

async fn start_sim(addr: &str, cancel: CancellationToken) -> SocketAddr {
    let l = tokio::net::TcpListener::bind(addr).await.unwrap();
    let a = l.local_addr().unwrap();
    tokio::spawn(miles_robot_sim::serve(
        l,
        ServerConfig::default(),
        Default::default(),
        cancel,
    ));
    a
}

async fn start_perception(models: &Path, cancel: CancellationToken) -> SocketAddr {
    let pc = PerceptionConfig {
        models: models.into(),
        ..Default::default()
    };
    let loaded = miles_perception::server::load(&pc, cancel.clone()).unwrap();
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let a = l.local_addr().unwrap();
    tokio::spawn(miles_perception::serve(
        l,
        loaded,
        Default::default(),
        cancel,
    ));
    a
}

/// Small jobs: 6 waypoints, one trajectory each, two tiny epochs, one evaluation seed.
fn small_defaults(models: &Path) -> JobConfig {
    let mut cfg = JobConfig {
        models_dir: models.into(),
        trainer: trainer(),
        train_args: "--epochs 2 --steps-per-epoch 2 --batch-size 4"
            .split(' ')
            .map(String::from)
            .collect(),
        baseline_train_args: "--epochs 1 --steps-per-epoch 2 --batch-size 4"
            .split(' ')
            .map(String::from)
            .collect(),
        ..Default::default()
    };
    cfg.collection.trajectories_per_waypoint = 1;
    cfg.collection.max_waypoints = 6;
    cfg.collection_segment_waypoints = 3;
    cfg.deploy.max_steps = 20;
    cfg.evaluation.seeds = vec![11000];
    cfg.reconnect.initial_backoff_s = 0.2;
    cfg
}

async fn start_daemon(
    data: &Path,
    robot: SocketAddr,
    perception: SocketAddr,
    defaults: JobConfig,
    cancel: CancellationToken,
) -> OrchestratorClient<Conn> {
    start_recording_daemon(data, &[robot], perception, defaults, None, cancel).await
}

/// A daemon over the robot pool `robots` that records its jobs with Rerun when `rerun` says
/// where.
async fn start_recording_daemon(
    data: &Path,
    robots: &[SocketAddr],
    perception: SocketAddr,
    defaults: JobConfig,
    rerun: Option<RerunTarget>,
    cancel: CancellationToken,
) -> OrchestratorClient<Conn> {
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let a = l.local_addr().unwrap();
    tokio::spawn(serve(
        l,
        DaemonConfig {
            data_root: data.into(),
            robot_addrs: robots.iter().map(|r| r.to_string()).collect(),
            perception_addr: perception.to_string(),
            defaults,
            resume: true,
            security: Default::default(),
            client: Default::default(),
            rerun,
            store: None,
        },
        cancel,
    ));
    OrchestratorClient::new(
        ClientSecurity::default()
            .connect(&a.to_string())
            .await
            .unwrap(),
    )
}

async fn start_job(
    c: &mut OrchestratorClient<Conn>,
    kind: v1::JobKind,
    config: serde_json::Value,
) -> Result<v1::Job, tonic::Status> {
    c.start_job(v1::StartJobRequest {
        kind: kind as i32,
        task: String::new(),
        run: String::new(),
        config_json: config.to_string(),
    })
    .await
    .map(|r| r.into_inner())
}

/// Watches until the job ends (or until `stop` says so); returns the events seen.
async fn watch_until(
    c: &mut OrchestratorClient<Conn>,
    id: &str,
    mut stop: impl FnMut(&v1::JobEvent) -> bool,
) -> Vec<v1::JobEvent> {
    let mut s = c
        .watch_job(v1::WatchJobRequest {
            id: id.into(),
            from_seq: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut events = vec![];
    while let Some(e) = tokio::time::timeout(Duration::from_secs(600), s.next())
        .await
        .expect("a job event within 10 minutes")
    {
        let e = e.unwrap();
        let done = stop(&e);
        events.push(e);
        if done {
            break;
        }
    }
    events
}

async fn get(c: &mut OrchestratorClient<Conn>, id: &str) -> v1::Job {
    c.get_job(v1::GetJobRequest { id: id.into() })
        .await
        .unwrap()
        .into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pipeline_job_runs_from_demo_to_evaluation_and_bad_requests_are_refused() {
    let (root, models) = root("daemon");
    let cancel = CancellationToken::new();
    // A pool of two simulators: the pipeline takes one; collection segments and evaluation
    // episodes spread over both.
    let sims = [
        start_sim("127.0.0.1:0", cancel.clone()).await,
        start_sim("127.0.0.1:0", cancel.clone()).await,
    ];
    let perception = start_perception(&models, cancel.clone()).await;
    let data = root.join("data");
    let recordings = root.join("rerun");
    let mut c = start_recording_daemon(
        &data,
        &sims,
        perception,
        small_defaults(&models),
        Some(RerunTarget::Dir(recordings.clone())),
        cancel.clone(),
    )
    .await;
    bad_requests_are_refused(&mut c).await;
    let (job, events, kept) = a_pipeline_runs_to_its_end(&mut c).await;
    the_pipeline_left_its_files(&data, &models, &job, events.len(), kept);
    the_pipeline_was_recorded(&recordings.join(format!("{}.rrd", job.id)), &events);
    // Watching a finished job replays its history and ends.
    let again = watch_until(&mut c, &job.id, |_| false).await;
    assert_eq!(again.len(), events.len());

    the_ablations_evaluate(&mut c).await;
    a_multi_stage_job_chains_its_stage_policies(&mut c, &data).await;
    a_multi_demo_job_evaluates_an_unseen_instance(&mut c, &data).await;
    a_small_calibration_runs(&mut c, &data).await;
    a_training_is_cancelled_while_it_trains(&mut c).await;
    cancel.cancel();
    let _ = std::fs::remove_dir_all(&root);
}

/// Bad requests: a clear status, nothing started.
async fn bad_requests_are_refused(c: &mut OrchestratorClient<Conn>) {
    let e = start_job(c, v1::JobKind::Unspecified, serde_json::json!({}))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    let e = c
        .start_job(v1::StartJobRequest {
            kind: v1::JobKind::Collect as i32,
            config_json: "{not json".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    let e = start_job(
        c,
        v1::JobKind::Pipeline,
        serde_json::json!({"collection": {"theta": "high"}}),
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("theta"), "{}", e.message());
    // No code and no paths from the wire; an unknown field is named.
    for (overrides, needle) in [
        (serde_json::json!({"trainer": "/bin/sh"}), "trainer"),
        (
            serde_json::json!({"train_args": ["--work-dir", "/"]}),
            "--work-dir",
        ),
        (
            serde_json::json!({"collection": {"thetaa": 0.9}}),
            "collection.thetaa",
        ),
    ] {
        let e = start_job(c, v1::JobKind::Pipeline, overrides)
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains(needle), "{}", e.message());
    }
    let e = c
        .start_job(v1::StartJobRequest {
            kind: v1::JobKind::Demo as i32,
            task: "../../etc".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    let e = start_job(c, v1::JobKind::Train, serde_json::json!({}))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("collect"), "{}", e.message());
    let e = c
        .get_job(v1::GetJobRequest { id: "nope".into() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
}

/// The pipeline, watched from start to end: its events and result. Returns the job, its
/// events and how many trajectories collection kept.
async fn a_pipeline_runs_to_its_end(
    c: &mut OrchestratorClient<Conn>,
) -> (v1::Job, Vec<v1::JobEvent>, u64) {
    let job = start_job(c, v1::JobKind::Pipeline, serde_json::json!({}))
        .await
        .unwrap();
    assert_eq!(job.task, "usb_insertion");
    assert_eq!(job.run, "usb_insertion");
    let events = watch_until(c, &job.id, |_| false).await;
    let last = events.last().unwrap();
    let done = get(c, &job.id).await;
    assert_eq!(
        done.state,
        v1::JobState::Succeeded as i32,
        "{}: {}",
        done.error,
        last.message
    );
    assert_eq!(last.state, v1::JobState::Succeeded as i32);
    // Sequence numbers are 1, 2, 3, … and every stage spoke.
    assert!(
        events
            .iter()
            .enumerate()
            .all(|(i, e)| e.seq == i as u64 + 1)
    );
    for kind in [
        "waypoint",
        "kept",
        "segment",
        "epoch",
        "registered",
        "episode",
    ] {
        assert!(events.iter().any(|e| e.kind == kind), "no {kind} event");
    }
    // Collection ran in segments of the demonstration across the two simulators.
    let segments: std::collections::BTreeSet<String> = events
        .iter()
        .filter(|e| e.kind == "segment")
        .map(|e| e.message.clone())
        .collect();
    assert!(segments.len() >= 2, "{segments:?}");
    let stages: Vec<&str> = events.iter().map(|e| e.stage.as_str()).collect();
    for s in ["demo", "collect", "train", "evaluate"] {
        assert!(stages.contains(&s), "{s} missing from {stages:?}");
    }
    let result: serde_json::Value = serde_json::from_str(&done.result_json).unwrap();
    let kept = result["collection"]["outcome"]["kept"].as_u64().unwrap();
    assert!(kept >= 1, "{result}");
    let methods: Vec<&str> = result["evaluation"]["methods"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["method"].as_str().unwrap())
        .collect();
    assert_eq!(methods, ["miles", "replay", "bc-demo"]);
    assert!(result["markdown"].as_str().unwrap().contains("| miles |"));
    // Protocol version 2: every method started from home and reached the demo's start by
    // MILES B.1, within a few millimetres by the judge.
    assert_eq!(result["evaluation"]["start"], "anywhere");
    for m in result["evaluation"]["methods"].as_array().unwrap() {
        let mm = m["median_start_error_mm"].as_f64().unwrap_or(f64::NAN);
        assert!(mm < 10.0, "B.1 start error {mm} mm: {m}");
    }
    (job, events, kept)
}

/// The job's Rerun recording, read back with Rerun's own decoder: the hand, its trajectory,
/// the wrist camera and wrench, DINO similarity during collection, the policy's actions, and
/// the job's events as a text log.
fn the_pipeline_was_recorded(rrd: &Path, events: &[v1::JobEvent]) {
    use rerun::log::{Chunk, LogMsg};
    let file = std::io::BufReader::new(std::fs::File::open(rrd).expect("a recording per job"));
    let mut rows = std::collections::BTreeMap::<String, usize>::new();
    for msg in re_log_encoding::Decoder::<LogMsg>::decode_eager(file).unwrap() {
        if let LogMsg::ArrowMsg(_, arrow) = msg.unwrap() {
            let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
            *rows.entry(chunk.entity_path().to_string()).or_default() += chunk.num_rows();
        }
    }
    for entity in [
        "/world/hand",
        "/world/trajectory",
        "/world/target",
        "/wrist/rgb",
        "/wrist/force",
        "/gripper/width",
        "/dino/similarity",
        "/policy/translation_mm",
        "/events",
    ] {
        assert!(
            rows.get(entity).is_some_and(|&n| n > 0),
            "no {entity} in {rows:?}"
        );
    }
    // Every event the job's stages emitted is in the text log (the registry's own state
    // changes are not stage events).
    let stage_events = events.iter().filter(|e| !e.stage.is_empty()).count();
    assert!(
        rows["/events"] >= stage_events,
        "{} of {stage_events} events",
        rows["/events"]
    );
    assert!(rows["/wrist/rgb"] >= 20, "{rows:?}");
}

/// On disk: the run's data, the evaluation files, the policies, the job's record and events.
fn the_pipeline_left_its_files(
    data: &Path,
    models: &Path,
    job: &v1::Job,
    events: usize,
    kept: u64,
) {
    let run = data.join("runs/usb_insertion");
    assert_eq!(
        DatasetStore::open_read_only(run.join("augmentations"))
            .unwrap()
            .episodes()
            .len() as u64,
        kept
    );
    assert_eq!(
        DatasetStore::open_read_only(run.join("dataset"))
            .unwrap()
            .episodes()
            .len() as u64,
        kept + 1
    );
    for f in [
        "evaluation.json",
        "evaluation.md",
        "evaluation.png",
        "evaluation.svg",
        "collection.json",
    ] {
        assert!(run.join(f).is_file(), "{f}");
    }
    let png = std::fs::read(run.join("evaluation.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    for name in ["usb_insertion-miles", "usb_insertion-bc-demo"] {
        assert!(
            models
                .join("policies")
                .join(name)
                .join("1/policy.onnx")
                .is_file()
        );
    }
    let lines = std::fs::read_to_string(data.join("jobs").join(&job.id).join("events.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(lines, events);
}

/// The methods of an evaluation's result, in the order of its table.
fn method_rows(result: &serde_json::Value) -> Vec<&str> {
    result["evaluation"]["methods"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["method"].as_str().unwrap())
        .collect()
}

/// A job started and watched to its end, which must be a success: its result and its events.
async fn run_to_success(
    c: &mut OrchestratorClient<Conn>,
    job: v1::StartJobRequest,
) -> (serde_json::Value, Vec<v1::JobEvent>) {
    let job = c.start_job(job).await.unwrap().into_inner();
    let events = watch_until(c, &job.id, |_| false).await;
    let done = get(c, &job.id).await;
    assert_eq!(done.state, v1::JobState::Succeeded as i32, "{}", done.error);
    (serde_json::from_str(&done.result_json).unwrap(), events)
}

/// The JSON details of a job's `episode` events.
fn episode_details(events: &[v1::JobEvent]) -> Vec<serde_json::Value> {
    events
        .iter()
        .filter(|e| e.kind == "episode")
        .map(|e| serde_json::from_str(&e.detail_json).unwrap())
        .collect()
}

/// The methods that isolate what MILES contributes, on the pipeline's run: the paper's
/// deployment alone, and the add-ons given to replay and to BC on the demo. The episodes spread
/// over the daemon's two simulators; one seed twice in a row runs on both, with one result.
async fn the_ablations_evaluate(c: &mut OrchestratorClient<Conn>) {
    let methods = ["miles-paper", "replay+align+search", "bc-demo+align+search"];
    let job = start_job(
        c,
        v1::JobKind::Evaluate,
        serde_json::json!({"evaluation": {"methods": methods, "seeds": [11000, 11000]}}),
    )
    .await
    .unwrap();
    let events = watch_until(c, &job.id, |_| false).await;
    let done = get(c, &job.id).await;
    assert_eq!(done.state, v1::JobState::Succeeded as i32, "{}", done.error);
    let r: serde_json::Value = serde_json::from_str(&done.result_json).unwrap();
    assert_eq!(method_rows(&r), methods, "{r}");
    assert_eq!(r["evaluation"]["robots"], 2, "{r}");
    let episodes = episode_details(&events);
    assert_eq!(episodes.len(), 6);
    let on = |robot: u64| episodes.iter().filter(|e| e["robot"] == robot).count();
    assert!(
        on(0) > 0 && on(1) > 0,
        "both robots ran episodes: {episodes:?}"
    );
    for m in methods {
        let runs: Vec<_> = episodes.iter().filter(|e| e["method"] == m).collect();
        assert_eq!(runs.len(), 2);
        assert_eq!(
            (&runs[0]["success"], &runs[0]["progress"]),
            (&runs[1]["success"], &runs[1]["progress"]),
            "the same seed gives the same episode on either robot: {runs:?}"
        );
    }
}

/// A request for a job of `kind` on `task` with these config overrides.
fn request(kind: v1::JobKind, task: &str, config: serde_json::Value) -> v1::StartJobRequest {
    v1::StartJobRequest {
        kind: kind as i32,
        task: task.into(),
        run: String::new(),
        config_json: config.to_string(),
    }
}

/// MILES B.6, small: an evaluation of the chain refused before its stage runs exist, a
/// multi-stage job refused with one stage; then the job trains both stages of pick_and_place
/// (each a run of its own) and evaluates the whole task as a chain of their policies, and of
/// their demonstrations' replays.
async fn a_multi_stage_job_chains_its_stage_policies(
    c: &mut OrchestratorClient<Conn>,
    data: &Path,
) {
    let methods = ["miles-chain", "replay-chain"];
    let chain = request(
        v1::JobKind::Evaluate,
        "pick_and_place",
        serde_json::json!({"evaluation": {"methods": methods}}),
    );
    let e = c.start_job(chain).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("pick_and_place_s0"), "{}", e.message());
    let b6 = |stages: usize| {
        let config = serde_json::json!({"multi_stage": {"stages": stages}});
        request(v1::JobKind::MultiStage, "pick_and_place", config)
    };
    let e = c.start_job(b6(1)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");

    let (r, events) = run_to_success(c, b6(2)).await;
    let stages: Vec<_> = r["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| &s["task"])
        .collect();
    assert_eq!(stages, ["pick_and_place_s0", "pick_and_place_s1"], "{r}");
    assert_eq!(method_rows(&r), methods, "{r}");
    let md = r["markdown"].as_str().unwrap();
    assert!(
        md.contains("over the runs of pick_and_place_s0, pick_and_place_s1"),
        "{md}"
    );
    assert!(data.join("runs/pick_and_place_s1/training.json").is_file());
    assert!(data.join("runs/pick_and_place/evaluation.json").is_file());
    let episodes = episode_details(&events);
    assert_eq!(episodes.len(), 2, "{episodes:?}");
    for e in &episodes {
        // Stage 0 ran in every chain (B.1 brought the arm to its start); how far the chain got
        // after it is the episode's result.
        let n = e["stages_completed"].as_u64().expect("a chain episode");
        assert!((1..=2).contains(&n), "{e}");
    }
}

/// MILES B.5, small: a multi-demo job refused with an instance on both sides; an evaluation of
/// a third bin refused before the training bins exist; then the job trains two bins (each a
/// run of its own), the shared policy on both, and evaluates the third bin by B.5's methods.
async fn a_multi_demo_job_evaluates_an_unseen_instance(
    c: &mut OrchestratorClient<Conn>,
    data: &Path,
) {
    let among = ["marker_in_bin", "marker_in_bin_i1"];
    let b5 = |eval: &[&str]| {
        let config =
            serde_json::json!({"multi_demo": {"train_instances": among, "eval_instances": eval}});
        request(v1::JobKind::MultiDemo, "marker_in_bin", config)
    };
    let e = c.start_job(b5(&["marker_in_bin_i1"])).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(
        e.message().contains("both a training and a held-out"),
        "{}",
        e.message()
    );
    let unseen = request(
        v1::JobKind::Evaluate,
        "marker_in_bin_i2",
        serde_json::json!({"evaluation": {"methods": ["miles-nearest"], "nearest_among": among}}),
    );
    let e = c.start_job(unseen).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("marker_in_bin"), "{}", e.message());

    let (r, events) = run_to_success(c, b5(&["marker_in_bin_i2"])).await;
    let instances = r["instances"].as_array().unwrap();
    assert_eq!(instances.len(), 2, "{r}");
    for i in instances {
        assert_eq!(i["reused"], false, "{i}");
        assert!(i["r"].as_u64().unwrap() >= 1, "{i}");
    }
    assert_eq!(r["shared"]["name"], "marker_in_bin-shared-miles", "{r}");
    let methods = [
        "miles-shared-nearest",
        "miles-nearest",
        "replay-nearest",
        "replay-random",
    ];
    let evaluation = &r["evaluations"][0];
    let rows: Vec<_> = evaluation["methods"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| &m["method"])
        .collect();
    assert_eq!(rows, methods, "{r}");
    assert_eq!(evaluation["task"], "marker_in_bin_i2", "{r}");
    // No R of its own: the table names the runs it chose among instead.
    let md = r["markdown"].as_str().unwrap();
    assert!(
        md.contains("over the runs of marker_in_bin, marker_in_bin_i1"),
        "{md}"
    );
    let runs = data.join("runs");
    assert!(runs.join("marker_in_bin_i1/training.json").is_file());
    assert!(runs.join("marker_in_bin_i2/evaluation.json").is_file());
    assert!(runs.join("marker_in_bin/multi-demo/summary.json").is_file());
    let episodes = episode_details(&events);
    assert_eq!(episodes.len(), 4, "{episodes:?}");
    for e in &episodes {
        let n = &e["nearest"];
        match e["method"].as_str().unwrap() {
            "replay-random" => {
                // B.1 ran against the drawn instance's look alone; DINO chose nothing.
                let drawn = n["drawn"].as_str().unwrap_or("");
                assert!(among.contains(&drawn), "{e}");
                assert!(n["b1"].is_null() || n["b1"] == drawn, "{e}");
                assert_eq!(n["similarities"].as_array().map(Vec::len), Some(0), "{e}");
            }
            // The shared policy's choice is made where it stops, if it stopped.
            "miles-shared-nearest" => assert!(n.is_object(), "{e}"),
            _ => {
                assert_eq!(n["similarities"].as_array().map(Vec::len), Some(2), "{e}");
                assert!(among.contains(&n["dino"].as_str().unwrap_or("")), "{e}");
            }
        }
    }
}

/// θ calibration, small: one task, collection over a 4-waypoint demonstration in its own
/// scene, two checks in a re-placed one.
async fn a_small_calibration_runs(c: &mut OrchestratorClient<Conn>, data: &Path) {
    let cal = start_job(
        c,
        v1::JobKind::Calibrate,
        serde_json::json!({"calibration": {"tasks": ["usb_insertion"], "checks": 2,
            "max_waypoints": 4, "patch_cuts": [0.6]}}),
    )
    .await
    .unwrap();
    let events = watch_until(c, &cal.id, |_| false).await;
    let cal = get(c, &cal.id).await;
    assert_eq!(cal.state, v1::JobState::Succeeded as i32, "{}", cal.error);
    let checks = events.iter().filter(|e| e.kind == "check").count() as u64;
    assert!(checks >= 3, "{checks} checks");
    let r: serde_json::Value = serde_json::from_str(&cal.result_json).unwrap();
    assert_eq!(
        r["positives"].as_u64().unwrap() + r["negatives"].as_u64().unwrap(),
        checks
    );
    assert!(
        r["positives"].as_u64().unwrap() >= 2,
        "the re-placed scene is disturbed: {r}"
    );
    assert!(r["theta"].as_f64().unwrap() > 0.0);
    assert!(
        r["markdown"]
            .as_str()
            .unwrap()
            .contains("paper: mean < 0.94")
    );
    assert!(data.join("calibration.json").is_file());
}

/// A train job on the same run now passes the precondition; cancel it while it trains.
async fn a_training_is_cancelled_while_it_trains(c: &mut OrchestratorClient<Conn>) {
    let train = start_job(
        c,
        v1::JobKind::Train,
        serde_json::json!({"train_args": ["--epochs", "50", "--steps-per-epoch", "2", "--batch-size", "4"]}),
    )
    .await
    .unwrap();
    watch_until(c, &train.id, |e| e.kind == "epoch").await;
    c.cancel_job(v1::CancelJobRequest {
        id: train.id.clone(),
    })
    .await
    .unwrap();
    let tail = watch_until(c, &train.id, |_| false).await;
    assert_eq!(
        tail.last().unwrap().state,
        v1::JobState::Cancelled as i32,
        "{:?}",
        tail.last()
    );
    let list = c
        .list_jobs(v1::ListJobsRequest {
            states: vec![v1::JobState::Cancelled as i32],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(list.len(), 1);
    assert_eq!(list[0].id, train.id);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn collection_resumes_after_a_daemon_restart_and_a_simulator_restart() {
    let (root, models) = root("resume");
    let services = CancellationToken::new();
    let sim_cancel = services.child_token();
    let sim = start_sim("127.0.0.1:0", sim_cancel.clone()).await;
    let perception = start_perception(&models, services.clone()).await;
    let data = root.join("data");
    let mut defaults = small_defaults(&models);
    defaults.collection.trajectories_per_waypoint = 2;
    // Enough waypoints after the simulator's restart (at waypoint 3) that the job still needs
    // the robot when the restart lands, even if the events reach this test late on a busy
    // machine (it once finished first, under load, and never saw the restart).
    defaults.collection.max_waypoints = 12;

    let daemon1 = CancellationToken::new();
    let mut c = start_daemon(&data, sim, perception, defaults.clone(), daemon1.clone()).await;
    let demo = start_job(&mut c, v1::JobKind::Demo, serde_json::json!({}))
        .await
        .unwrap();
    watch_until(&mut c, &demo.id, |_| false).await;
    assert_eq!(
        get(&mut c, &demo.id).await.state,
        v1::JobState::Succeeded as i32
    );
    let job = start_job(&mut c, v1::JobKind::Collect, serde_json::json!({}))
        .await
        .unwrap();
    // Stop the daemon while it collects at waypoint 2.
    watch_until(&mut c, &job.id, |e| e.kind == "waypoint" && e.current == 2).await;
    daemon1.cancel();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let progress: serde_json::Value = serde_json::from_slice(
        &std::fs::read(data.join("runs/usb_insertion/collection-progress.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(progress["next_waypoint"], 2);

    // A new daemon on the same data directory picks the job up where it stopped; meanwhile
    // the simulator goes away and comes back on the same port.
    let daemon2 = CancellationToken::new();
    let mut c = start_daemon(&data, sim, perception, defaults, daemon2.clone()).await;
    let mut restarted = false;
    let events = watch_until(&mut c, &job.id, |e| {
        if !restarted && e.kind == "waypoint" && e.current == 3 {
            restarted = true;
            sim_cancel.cancel();
            let token = services.child_token();
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_secs(1)).await;
                start_sim(&sim.to_string(), token).await;
            });
        }
        false
    })
    .await;
    let kinds: Vec<&str> = events.iter().map(|e| e.kind.as_str()).collect();
    let done = get(&mut c, &job.id).await;
    assert!(restarted);
    // Resumed twice: after the daemon restart and after reconnecting to the simulator.
    assert_eq!(
        kinds.iter().filter(|k| **k == "resumed").count(),
        2,
        "{kinds:?}"
    );
    assert!(kinds.contains(&"reconnecting"), "{kinds:?}");
    assert_eq!(done.state, v1::JobState::Succeeded as i32, "{}", done.error);
    assert_eq!(done.resumes, 1);
    let result: serde_json::Value = serde_json::from_str(&done.result_json).unwrap();
    let kept = result["collection"]["outcome"]["kept"].as_u64().unwrap();
    let aug = DatasetStore::open_read_only(data.join("runs/usb_insertion/augmentations")).unwrap();
    assert_eq!(aug.episodes().len() as u64, kept);
    let waypoints: std::collections::BTreeSet<u32> =
        aug.episodes().iter().filter_map(|e| e.waypoint).collect();
    // Trajectories from before the daemon restart and from after the simulator restart.
    assert!(
        waypoints.contains(&0) && waypoints.iter().any(|&k| k >= 3),
        "{waypoints:?}"
    );
    daemon2.cancel();
    services.cancel();
    let _ = std::fs::remove_dir_all(&root);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_self_replay_job_segments_collects_trains_and_evaluates_with_distractors() {
    let (root, models) = root("self-replay");
    let cancel = CancellationToken::new();
    let sim = start_sim("127.0.0.1:0", cancel.clone()).await;
    let perception = start_perception(&models, cancel.clone()).await;
    let data = root.join("data");
    let mut cfg = small_defaults(&models);
    cfg.self_replay.algorithm.sampling.samples_per_stage = 4;
    cfg.self_replay.algorithm.test_time.max_steps = 30;
    cfg.self_replay.distractors = 1;
    cfg.self_replay.active_iterations = 1;
    cfg.self_replay.train_args = "--epochs 1 --steps-per-epoch 3 --batch-size 8"
        .split(' ')
        .map(String::from)
        .collect();
    let mut c = start_daemon(&data, sim, perception, cfg, cancel.clone()).await;

    let done = self_replay_jobs_run(&mut c).await;
    let run = data.join("runs/pick_and_place/self-replay");
    the_self_replay_collection_is_labelled(&run);
    the_self_replay_network_is_registered_and_evaluated(&models, &done);
    assert!(run.join("evaluation.md").is_file());
    cancel.cancel();
    let _ = std::fs::remove_dir_all(&root);
}

/// A task without gripper events cannot be cut into stages: the job says so. Then the
/// pick_and_place job runs to its end; returns its record.
async fn self_replay_jobs_run(c: &mut OrchestratorClient<Conn>) -> v1::Job {
    let job = c
        .start_job(v1::StartJobRequest {
            kind: v1::JobKind::SelfReplay as i32,
            task: "usb_insertion".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    watch_until(c, &job.id, |_| false).await;
    let failed = get(c, &job.id).await;
    assert_eq!(failed.state, v1::JobState::Failed as i32);
    assert!(failed.error.contains("gripper event"), "{}", failed.error);

    let job = c
        .start_job(v1::StartJobRequest {
            kind: v1::JobKind::SelfReplay as i32,
            task: "pick_and_place".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let events = watch_until(c, &job.id, |_| false).await;
    let done = get(c, &job.id).await;
    assert_eq!(done.state, v1::JobState::Succeeded as i32, "{}", done.error);
    for kind in [
        "stage",
        "trajectory",
        "interaction",
        "epoch",
        "registered",
        "episode",
    ] {
        assert!(events.iter().any(|e| e.kind == kind), "no {kind} event");
    }
    done
}

/// Two stages cut at the grasp and the release; 4 labelled reaching trajectories each.
fn the_self_replay_collection_is_labelled(run: &Path) {
    let stages: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("stages.json")).unwrap()).unwrap();
    assert_eq!(stages.as_array().unwrap().len(), 2);
    let episodes = DatasetStore::open_read_only(run.join("dataset"))
        .unwrap()
        .read_all()
        .unwrap();
    // Self-Replay's 4 per stage (its straight flights leave the scene as it was), then Active
    // Self-Replay's 4 per stage driven by the network — fewer where the disturbance check
    // stopped a stage (that flight dropped, the scene reset, the stage resumed from its next
    // sample).
    let round = |i: u32| -> serde_json::Value {
        let f = run.join(format!("collection-{i}.json"));
        serde_json::from_slice(&std::fs::read(f).unwrap()).unwrap()
    };
    let first = round(0);
    assert_eq!(first["episodes"], 8, "{first}");
    assert_eq!(first["disturbances"].as_array().unwrap().len(), 0);
    let active = round(1);
    let kept = active["episodes"].as_u64().unwrap();
    assert_eq!(episodes.len() as u64, 8 + kept);
    let per_stage = active["per_stage"].as_array().unwrap();
    assert_eq!(per_stage.len(), 2, "every stage is collected: {active}");
    for s in per_stage {
        let driven = ["network_reached", "network_false_reached", "network_lost"]
            .iter()
            .map(|k| s[k].as_u64().unwrap())
            .sum::<u64>();
        let tried = s["disturbed"]
            .as_array()
            .map_or(4, |d| d[0].as_u64().unwrap() + 1);
        assert_eq!(driven + s["refused"].as_u64().unwrap(), tried, "{s}");
    }
    for e in &episodes {
        let stage = e.waypoint.unwrap();
        assert!(e.frames.iter().all(|f| f.stage == stage));
        assert!(
            e.frames.last().unwrap().reached,
            "a flight ends at its bottleneck"
        );
    }
    assert_eq!(
        episodes.iter().filter(|e| e.waypoint == Some(1)).count() as u64,
        4 + per_stage[1]["trajectories"].as_u64().unwrap()
    );
}

/// The network is registered with its keypoint picture; evaluation ran both methods in
/// both conditions.
fn the_self_replay_network_is_registered_and_evaluated(models: &Path, done: &v1::Job) {
    let dir = models.join("policies/pick_and_place-self-replay/2");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("policy.json")).unwrap()).unwrap();
    assert_eq!(manifest["kind"], "self_replay");
    let (_, w, h) =
        miles::codec::decode_png(&std::fs::read(dir.join("keypoints.png")).unwrap()).unwrap();
    assert!(w > 0 && h > 0);
    let result: serde_json::Value = serde_json::from_str(&done.result_json).unwrap();
    let rows: Vec<(String, u64, u64)> = result["evaluation"]["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["method"].as_str().unwrap().to_string(),
                r["distractors"].as_u64().unwrap(),
                r["episodes"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        rows,
        [
            ("self-replay".to_string(), 0, 1),
            ("replay".to_string(), 0, 1),
            ("self-replay".to_string(), 1, 1),
            ("replay".to_string(), 1, 1),
        ]
    );
}

/// robosuite's Panda (services/robosuite-bridge) behind miles.v1, driven by the orchestrator's
/// unchanged robot client: a demonstration of robosuite's Lift and a short MILES collection
/// around its first waypoints (motions out and back, DINO checks against the bridge's camera).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_orchestrator_runs_a_demonstration_and_a_collection_on_robosuites_panda() {
    let (root, models) = root("robosuite");
    let bridge = miles_e2e::Service::robosuite_bridge("lift", Some(&root.join("bridge.log")));
    let cancel = CancellationToken::new();
    let perception = start_perception(&models, cancel.clone()).await;
    let data = root.join("data");
    let mut defaults = small_defaults(&models);
    defaults.task = "lift".into();
    defaults.collection.max_waypoints = 2;
    let robot: SocketAddr = bridge.addr.parse().unwrap();
    let mut c = start_daemon(&data, robot, perception, defaults, cancel.clone()).await;

    let demo = start_job(&mut c, v1::JobKind::Demo, serde_json::json!({}))
        .await
        .unwrap();
    watch_until(&mut c, &demo.id, |_| false).await;
    let done = get(&mut c, &demo.id).await;
    assert_eq!(done.state, v1::JobState::Succeeded as i32, "{}", done.error);
    let demos = DatasetStore::open_read_only(data.join("runs/lift/demo")).unwrap();
    let frames = demos.episodes()[0].length;
    assert!(frames > 20, "a demonstration of {frames} frames");

    let job = start_job(&mut c, v1::JobKind::Collect, serde_json::json!({}))
        .await
        .unwrap();
    let events = watch_until(&mut c, &job.id, |_| false).await;
    let done = get(&mut c, &job.id).await;
    assert_eq!(done.state, v1::JobState::Succeeded as i32, "{}", done.error);
    let waypoints = events.iter().filter(|e| e.kind == "waypoint").count();
    assert!(
        waypoints >= 1,
        "{:?}",
        events.iter().map(|e| &e.kind).collect::<Vec<_>>()
    );
    let result: serde_json::Value = serde_json::from_str(&done.result_json).unwrap();
    let outcome = &result["collection"]["outcome"];
    let kept = outcome["kept"].as_u64().unwrap();
    let aug = DatasetStore::open_read_only(data.join("runs/lift/augmentations")).unwrap();
    assert_eq!(aug.episodes().len() as u64, kept, "{outcome}");
    assert!(kept >= 1, "no trajectory kept on robosuite: {outcome}");
    cancel.cancel();
    drop(bridge);
    let _ = std::fs::remove_dir_all(&root);
}

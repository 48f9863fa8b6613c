//! The MILES pipeline end to end over loopback gRPC, kept small: a real simulator, the real
//! DINO model and ONNX Runtime in the perception service, a real training job of the
//! `miles-trainer` binary, deployment and evaluation on a held-out seed.

use std::path::PathBuf;

use miles::store::DatasetStore;
use miles_orchestrator::clients::{GrpcPerception, GrpcRobot, SimEnv, connect};
use miles_orchestrator::pipeline::{self, PipelineConfig};
use miles_perception::PerceptionConfig;
use miles_robot_sim::ServerConfig;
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn miles_pipeline_runs_from_demo_to_evaluation() {
    let root = std::env::temp_dir().join(format!("miles-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    // A models directory of our own (so test policies stay out of the real registry) that
    // shares the ONNX Runtime library and the DINO model.
    let models = root.join("models");
    std::fs::create_dir_all(&models).unwrap();
    for d in ["onnxruntime", "dino-int8"] {
        std::os::unix::fs::symlink(real_models().join(d), models.join(d)).unwrap();
    }
    let cancel = CancellationToken::new();
    let sim_listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let sim_addr = sim_listener.local_addr().unwrap();
    tokio::spawn(miles_robot_sim::serve(
        sim_listener,
        ServerConfig::default(),
        cancel.clone(),
    ));
    let pc = PerceptionConfig {
        models: models.clone(),
        ..Default::default()
    };
    let loaded = miles_perception::server::load(&pc, cancel.clone()).unwrap();
    let p_listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let p_addr = p_listener.local_addr().unwrap();
    tokio::spawn(miles_perception::serve(p_listener, loaded, cancel.clone()));

    let mut cfg = PipelineConfig {
        data_dir: root.join("run"),
        models_dir: models.clone(),
        trainer: trainer(),
        train_args: "--epochs 2 --steps-per-epoch 2 --batch-size 4"
            .split(' ')
            .map(String::from)
            .collect(),
        eval_seeds: vec![10000],
        ..Default::default()
    };
    cfg.collection.trajectories_per_waypoint = 1;
    cfg.collection.max_waypoints = 6;
    cfg.deploy.max_steps = 20;
    let rc = connect(&sim_addr.to_string()).await.unwrap();
    let report = pipeline::run(
        &cfg,
        GrpcRobot::new(rc.clone(), cfg.image_size),
        GrpcPerception::new(connect(&p_addr.to_string()).await.unwrap()),
        SimEnv::new(rc),
    )
    .await
    .unwrap();

    assert_eq!(report.demo_waypoints, 6);
    let c = &report.collection;
    assert!(c.kept >= 1, "{c:?}");
    assert!(c.r <= 5);
    assert_eq!(report.fused_episodes, c.kept + 1);
    // Every kept trajectory is in the augmentation store, the fused ones in the dataset.
    let aug = DatasetStore::open(cfg.data_dir.join("augmentations")).unwrap();
    assert_eq!(aug.episodes().len(), c.kept);
    let ds = DatasetStore::open(cfg.data_dir.join("dataset")).unwrap();
    assert_eq!(ds.episodes().len(), report.fused_episodes);
    assert_eq!(ds.total_frames(), report.fused_frames);
    // Both policies were trained, registered and served; every method ran the same episode.
    for name in ["usb_insertion-miles", "usb_insertion-bc-demo"] {
        assert!(
            models
                .join("policies")
                .join(name)
                .join("1/policy.onnx")
                .is_file(),
            "{name}"
        );
    }
    let methods: Vec<&str> = report.methods.iter().map(|m| m.method.as_str()).collect();
    assert_eq!(methods, ["miles", "replay", "bc-demo"]);
    assert!(report.methods.iter().all(|m| m.episodes == 1));
    assert!(report.methods[0].mean_policy_steps >= 1.0);
    let table = pipeline::markdown(&report);
    assert!(table.contains("| miles |"), "{table}");
    cancel.cancel();
    std::fs::remove_dir_all(&root).unwrap();
}

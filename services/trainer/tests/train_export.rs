//! The trainer against the real things around it: simulator demonstrations as data, ONNX
//! Runtime (through the perception service's own loading path) as the judge of the export.

use std::path::PathBuf;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use miles::dataset::{EpisodeKind, episode_from_observations};
use miles_perception::actor::Rgb;
use miles_perception::policy::PolicyModel;
use miles_perception::runtime;
use miles_robot_sim::demo::run_demonstration;
use miles_robot_sim::episode::{Episode as SimEpisode, Variation};
use miles_robot_sim::tasks::TaskKind;
use miles_robot_sim::world::RobotConfig;
use miles_store::DatasetStore;
use miles_trainer::TrainError;
use miles_trainer::data::{self, Batch};
use miles_trainer::export;
use miles_trainer::nets::{Architecture, BcPolicy, Dsae, DsaeConfig, PolicyConfig};
use miles_trainer::train::{self, Progress, TrainConfig, masked_mse, to_tensors};
use ort::value::Tensor as OrtTensor;
use rand::{Rng, SeedableRng};
use tokio_util::sync::CancellationToken;

fn models() -> PathBuf {
    std::env::var_os("MILES_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.cache/models"))
}

fn env() -> ort::environment::Environment {
    let lib = runtime::find_library(&models()).expect("run scripts/fetch-models.sh");
    runtime::environment(&lib).expect("ONNX Runtime")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("miles-trainer-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn random_batch(b: usize, t: usize, size: usize, seed: u64) -> Batch {
    Batch::random(b, t, size, seed)
}

/// A policy whose weights and batch-norm statistics have moved away from their initial values.
fn trained_a_little(arch: Architecture, size: usize) -> BcPolicy {
    let device = Device::default().autodiff();
    device.seed(7);
    let mut model = BcPolicy::new(&PolicyConfig::new(arch, size), &device);
    let mut optim = AdamWConfig::new().init();
    for s in 0..2 {
        let b = random_batch(2, 3, size, s);
        let (images, wrench, action, mask) = to_tensors(b, size, &device);
        let (pred, _) = model.forward(images, wrench, None);
        let loss = masked_mse(pred, action, mask);
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(1e-2, model, grads);
    }
    model.valid()
}

/// burn's forward over a 3-frame sequence vs the exported model stepped three times by the
/// perception service's PolicyModel (its preprocessing, its state handling).
fn check_policy_export(arch: Architecture) {
    let size = 64usize;
    let model = trained_a_little(arch, size);
    let device = Device::default();
    let dir = tmp(arch.name());
    let onnx = export::export_policy(&model, size);
    let norm = data::Normalisation {
        wrench_mean: [0.5, -0.2, 1.0, 0.0, 0.01, -0.02],
        wrench_std: [2.0, 2.0, 3.0, 0.1, 0.1, 0.2],
        action: miles::action::ActionScaling {
            min: [-0.01; 7],
            max: [0.01; 7],
        },
    };
    let hidden = model.lstm.hidden;
    let manifest = serde_json::json!({
        "name": "t", "version": 1, "kind": "policy", "file": "policy.onnx",
        "sha256": train::hex(&<sha2::Sha256 as sha2::Digest>::digest(&onnx)),
        "image": {"input": "image", "size": size, "resize": size, "mean": data::IMAGE_MEAN, "std": data::IMAGE_STD},
        "wrench": {"input": "wrench", "mean": norm.wrench_mean, "std": norm.wrench_std},
        "state": [{"input": "h_in", "output": "h_out", "shape": [1, 1, hidden]},
                  {"input": "c_in", "output": "c_out", "shape": [1, 1, hidden]}],
        "action": {"output": "action", "min": norm.action.min, "max": norm.action.max, "gripper_threshold": 0.5}
    });
    std::fs::write(dir.join("policy.onnx"), &onnx).unwrap();
    std::fs::write(dir.join("policy.json"), manifest.to_string()).unwrap();
    let mut served = PolicyModel::load(&env(), &dir.join("policy.json"), 1).unwrap();

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let pre = data::preprocess(size as u32);
    let mut images = Vec::new();
    let mut wrenches = Vec::new();
    let mut raw_images = Vec::new();
    let mut raw_wrenches = Vec::new();
    for _ in 0..3 {
        // A wrist image of another size, as a camera gives it: the service resizes it.
        let rgb: Vec<u8> = (0..96 * 80 * 3).map(|_| rng.random()).collect();
        images.extend(miles::vision::preprocess_rgb8(96, 80, &rgb, &pre).unwrap());
        raw_images.push(rgb);
        let w: [f64; 6] = std::array::from_fn(|_| rng.random_range(-5.0..5.0));
        wrenches.extend((0..6).map(|i| (w[i] as f32 - norm.wrench_mean[i]) / norm.wrench_std[i]));
        raw_wrenches.push(w);
    }
    let (expected, _) = model.forward(
        Tensor::<5>::from_data(TensorData::new(images, [1, 3, 3, size, size]), &device),
        Tensor::<3>::from_data(TensorData::new(wrenches, [1, 3, 6]), &device),
        None,
    );
    let expected: Vec<f32> = expected.into_data().convert::<f32>().try_to_vec().unwrap();
    let mut state = served.initial_state();
    let mut worst = 0f32;
    for t in 0..3 {
        let img = Rgb {
            width: 96,
            height: 80,
            data: raw_images[t].clone(),
        };
        let out = served.step(&img, &raw_wrenches[t], &mut state).unwrap();
        for k in 0..7 {
            worst = worst.max((out.raw[k] - expected[t * 7 + k]).abs());
        }
    }
    // f32 through different convolution kernels (burn flex, ONNX Runtime's MLAS) in different
    // summation orders, after a little training with parallel reductions: the compact network
    // stays inside 1e-4; ResNet-18's 20 layers came to 1.45e-4 once (a loaded machine, the
    // clean-clone CI compiling beside it). A wrong export is off by orders of magnitude more.
    let tolerance = match arch {
        Architecture::Compact => 1e-4,
        Architecture::MilesResnet18 => 5e-4,
    };
    assert!(
        worst <= tolerance,
        "{}: max |burn − ONNX Runtime| = {worst} (tolerance {tolerance})",
        arch.name()
    );
    // Not trivially equal: the outputs move from step to step.
    assert!((expected[0] - expected[14]).abs() > 1e-6);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn compact_policy_export_equals_burn_through_onnx_runtime() {
    check_policy_export(Architecture::Compact);
}

#[test]
fn resnet18_policy_export_equals_burn_through_onnx_runtime() {
    check_policy_export(Architecture::MilesResnet18);
}

#[test]
fn keypoint_network_export_equals_burn_through_onnx_runtime() {
    // Per-stage heads (picked by the stage's argmax) with RGB reconstruction, so the export's
    // [B, 3·r²] output is checked too; then shared heads with grayscale.
    for (per_stage_heads, recon_channels) in [(true, 3), (false, 1)] {
        check_keypoint_export(DsaeConfig {
            stages: 3,
            recon_channels,
            per_stage_heads,
            ..Default::default()
        });
    }
}

fn check_keypoint_export(cfg: DsaeConfig) {
    let device = Device::default();
    // Eight images, each a bright square somewhere else, so the keypoints (and with the
    // sharpened stage head, the argmax) differ and more than one stage's heads answer.
    let n = 8;
    let mut images = vec![-1f32; n * 3 * 64 * 64];
    for i in 0..n {
        let (x0, y0) = ((i * 7) % 48, (i * 13) % 48);
        for c in 0..3 {
            for y in y0..y0 + 16 {
                for x in x0..x0 + 16 {
                    images[((i * 3 + c) * 64 + y) * 64 + x] = 2.0;
                }
            }
        }
    }
    let x = Tensor::<4>::from_data(TensorData::new(images.clone(), [n, 3, 64, 64]), &device);
    // The seed is the backend's, shared with the tests running beside this one, so the
    // initialisation is not fixed: draw networks until one whose (sharpened) stage head
    // picks at least two stages on the batch.
    let (model, out) = (0..50)
        .find_map(|attempt| {
            device.seed(5 + attempt);
            let mut model = Dsae::new(&cfg, &device);
            for l in [&mut model.stage1, &mut model.stage] {
                l.weight = burn::module::Param::from_tensor(l.weight.val() * 30.0);
            }
            let out = model.forward(x.clone());
            let logits: Vec<f32> = out
                .stage_logits
                .clone()
                .into_data()
                .convert::<f32>()
                .try_to_vec()
                .unwrap();
            let picked: std::collections::BTreeSet<usize> = logits
                .chunks(cfg.stages)
                .map(|l| {
                    (0..cfg.stages)
                        .max_by(|a, b| l[*a].total_cmp(&l[*b]))
                        .unwrap()
                })
                .collect();
            (picked.len() >= 2).then_some((model, out))
        })
        .expect("a network whose stage head picks two stages on the batch");
    let onnx = export::export_dsae(&model, 64, cfg.stages);
    let mut session = runtime::session(&env(), &onnx, 1).unwrap();
    let input = OrtTensor::from_array(([n, 3, 64, 64], images.into_boxed_slice())).unwrap();
    let outputs = session.run(ort::inputs!["image" => input]).unwrap();
    for (name, t) in [
        ("keypoints", out.keypoints),
        ("action", out.action),
        ("stage_logits", out.stage_logits),
        ("reached_logit", out.reached_logit),
        ("reconstruction", out.reconstruction),
    ] {
        let expected: Vec<f32> = t.into_data().convert::<f32>().try_to_vec().unwrap();
        let (_, got) = outputs[name].try_extract_tensor::<f32>().unwrap();
        assert_eq!(got.len(), expected.len(), "{name}");
        let worst = got
            .iter()
            .zip(&expected)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst <= 1e-4, "{name}: max |burn − ONNX Runtime| = {worst}");
    }
}

/// A dataset of real simulator demonstrations (wrist camera 64², wrench, actions from poses).
fn demo_dataset(root: &std::path::Path, seeds: std::ops::Range<u64>) {
    let mut store = DatasetStore::open(root).unwrap();
    for seed in seeds {
        let mut ep = SimEpisode::reset(
            TaskKind::UsbInsertion,
            seed,
            Variation::default(),
            RobotConfig::default(),
        );
        let frames = run_demonstration(&mut ep, 10.0, 64).unwrap();
        let obs: Vec<_> = frames.into_iter().map(|f| f.observation).collect();
        let e =
            episode_from_observations(&obs, EpisodeKind::Demo, "usb_insertion", None, 10.0, &[])
                .unwrap();
        store.append(&e).unwrap();
    }
}

#[test]
fn training_registers_a_policy_the_perception_service_loads_and_resumes_after_a_crash() {
    let root = tmp("job");
    let dataset = root.join("dataset");
    demo_dataset(&dataset, 1..5);
    let cfg = TrainConfig {
        dataset: dataset.clone(),
        models: root.join("models"),
        name: "usb".into(),
        epochs: 3,
        steps_per_epoch: 4,
        batch_size: 4,
        seq_len: 6,
        seed: 11,
        ..Default::default()
    };

    // First attempt: stopped after the first epoch's checkpoint (as a crash or Ctrl-C would).
    let cancel = CancellationToken::new();
    let c2 = cancel.clone();
    let err = train::run(&cfg, &cancel, |p| {
        if let Progress::Checkpoint { epoch: 1, .. } = p {
            c2.cancel();
        }
    })
    .unwrap_err();
    assert!(matches!(err, TrainError::Cancelled), "{err}");
    assert!(cfg.work_dir().join("state.json").is_file());

    // Second attempt picks up after epoch 1.
    let mut epochs_run = Vec::new();
    let report = train::run(&cfg, &CancellationToken::new(), |p| {
        if let Progress::Epoch { epoch, .. } = p {
            epochs_run.push(epoch);
        }
    })
    .unwrap();
    assert_eq!(report.resumed_from_epoch, 1);
    assert_eq!(epochs_run, vec![2, 3]);
    assert_eq!(report.train_loss.len(), 3);
    assert!(report.train_loss.iter().all(|l| l.is_finite()));
    assert!(
        report.train_loss[2] < report.train_loss[0],
        "loss did not fall: {:?}",
        report.train_loss
    );
    assert_eq!(
        report.validation_loss.iter().flatten().count(),
        3,
        "one of 4 episodes held out"
    );
    assert_eq!(report.version, 1);
    for f in [
        "policy.onnx",
        "policy.json",
        "report.json",
        "loss.png",
        "loss.svg",
        "weights.bpk",
    ] {
        assert!(report.dir.join(f).is_file(), "{f} missing");
    }
    assert!(
        !cfg.work_dir().join("state.json").exists(),
        "a finished job is not resumable"
    );

    // The perception service's loader accepts it and a step gives a finite action.
    let mut served = PolicyModel::load(&env(), &report.dir.join("policy.json"), 1).unwrap();
    let ds = DatasetStore::open(&dataset).unwrap();
    let ep = ds.read(0).unwrap();
    let mut state = served.initial_state();
    let f = &ep.frames[0];
    let out = served
        .step(
            &Rgb {
                width: 64,
                height: 64,
                data: f.rgb.clone(),
            },
            &f.wrench.map(|v| v as f64),
            &mut state,
        )
        .unwrap();
    assert!(out.raw.iter().all(|v| v.is_finite()));

    // A second job registers the next version.
    let again = TrainConfig {
        epochs: 1,
        steps_per_epoch: 1,
        ..cfg.clone()
    };
    let r2 = train::run(&again, &CancellationToken::new(), |_| {}).unwrap();
    assert_eq!(r2.version, 2);
    std::fs::remove_dir_all(root).unwrap();
}

/// `miles-trainer train --store`, as a cluster's pod runs it: the dataset read from the store,
/// a pod killed after its first checkpoint, a new pod (same scratch path, emptied) resuming
/// from the checkpoint in the store, the version published to the store's registry.
#[test]
fn a_store_job_resumes_from_the_stores_checkpoint_and_publishes_its_version() {
    use std::io::BufRead;
    let root = tmp("store");
    let store = root.join("bucket");
    demo_dataset(&store.join("runs/r1/dataset"), 1..5);
    let url = format!("file://{}", store.display());
    let scratch = root.join("pod");
    let pod = |epochs: &str| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_miles-trainer"));
        c.args(["train", "--store", &url, "--scratch"])
            .arg(&scratch)
            .args([
                "--dataset",
                "runs/r1/dataset",
                "--work-dir",
                "runs/r1/checkpoints/usb",
                "--name",
                "usb",
                "--epochs",
                epochs,
                "--steps-per-epoch",
                "3",
                "--batch-size",
                "4",
                "--seq-len",
                "6",
                "--json",
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null());
        c
    };
    let events = |out: &str| -> Vec<serde_json::Value> {
        out.lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    };

    // The first pod is lost right after its first epoch's checkpoint.
    let mut first = pod("3").spawn().unwrap();
    let lines = std::io::BufReader::new(first.stdout.take().unwrap()).lines();
    for line in lines {
        if line.unwrap().contains(r#""event":"checkpoint""#) {
            break;
        }
    }
    first.kill().unwrap();
    first.wait().unwrap();
    let checkpoint = store.join("runs/r1/checkpoints/usb");
    for f in ["model.bpk", "optimizer.bin", "state.json"] {
        assert!(checkpoint.join(f).is_file(), "{f} not in the store");
    }

    // Its replacement resumes after epoch 1 and publishes v1.
    let out = pod("3").output().unwrap();
    assert!(out.status.success());
    let ev = events(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(ev[0]["event"], "started");
    assert_eq!(ev[0]["resumed_from_epoch"], 1);
    let epochs: Vec<u64> = ev
        .iter()
        .filter(|e| e["event"] == "epoch")
        .map(|e| e["epoch"].as_u64().unwrap())
        .collect();
    assert_eq!(epochs, [2, 3]);
    assert_eq!(ev.last().unwrap()["event"], "finished");
    assert_eq!(ev.last().unwrap()["version"], 1);
    let v1 = store.join("policies/usb/1");
    for f in ["policy.onnx", "policy.json", "weights.bpk"] {
        assert!(v1.join(f).is_file(), "{f} not published");
    }
    assert!(
        !checkpoint.join("state.json").exists(),
        "a finished job is no resume point"
    );

    // The next job on another machine registers the store's next version.
    let out = pod("1").output().unwrap();
    assert!(out.status.success());
    let ev = events(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(ev[0]["resumed_from_epoch"], 0);
    assert_eq!(ev.last().unwrap()["version"], 2);
    assert!(store.join("policies/usb/2/policy.json").is_file());
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn bad_datasets_fail_fast_with_a_clear_message() {
    let root = tmp("bad");
    let run = |dataset: PathBuf| {
        let cfg = TrainConfig {
            dataset,
            models: root.join("models"),
            ..Default::default()
        };
        train::run(&cfg, &CancellationToken::new(), |_| {})
            .unwrap_err()
            .to_string()
    };
    let e = run(root.join("nowhere"));
    assert!(e.contains("not a dataset"), "{e}");
    // An empty dataset.
    DatasetStore::open(root.join("empty")).unwrap();
    let e = run(root.join("empty"));
    assert!(e.contains("no frames"), "{e}");
    // NaN actions.
    let mut store = DatasetStore::open(root.join("nan")).unwrap();
    let mut ep = miles::dataset::Episode {
        index: 0,
        kind: EpisodeKind::Demo,
        task: "t".into(),
        waypoint: None,
        width: 16,
        height: 16,
        fps: 10.0,
        frames: vec![
            miles::dataset::Frame {
                rgb: vec![9; 16 * 16 * 3],
                wrench: [0.0; 6],
                ee_pose: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                action: [0.0; 7],
                stage: 0,
                reached: false,
            };
            3
        ],
    };
    ep.frames[2].action[1] = f32::NAN;
    store.append(&ep).unwrap();
    let e = run(root.join("nan"));
    assert!(e.contains("action is not finite"), "{e}");
    std::fs::remove_dir_all(root).unwrap();
}

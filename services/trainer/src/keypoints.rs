//! Self-Replay's networks as a training job (seed 6.1): a deep spatial autoencoder on 64² RGB
//! learns K keypoints by reconstructing a small grayscale image, and MLP heads on the keypoints
//! learn the reaching action toward the stage's bottleneck, the stage, and "bottleneck reached"
//! — all from the (observation, optimal action, stage, reached) frames Self-Replay collected.
//! Exported to ONNX and registered like a MILES policy (manifest kind `"self_replay"`), with a
//! picture of what the keypoints track (image, reconstruction, keypoints: the seed's Figure 8).

use std::path::PathBuf;
use std::time::Instant;

use burn::module::Module;
use burn::prelude::*;
use burn::tensor::activation::{log_softmax, softplus};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tokio_util::sync::CancellationToken;

use crate::TrainError;
use crate::data::{self, AugmentConfig, IMAGE_MEAN, IMAGE_STD, Normalisation};
use crate::export::{self, names};
use crate::nets::{Dsae, DsaeConfig};
use crate::train::{Progress, VersionFiles, hex, load_episodes, optimizer_step, version_dir};
use miles::manifest::{self, PolicyManifest, SelfReplayOutputs};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct KeypointTrainConfig {
    pub dataset: PathBuf,
    pub models: PathBuf,
    pub name: String,
    /// 0 = one past the newest registered version.
    pub version: u32,
    pub image_size: u32,
    pub keypoints: usize,
    pub recon_size: usize,
    /// 1: reconstruct grayscale (default); 3: RGB, for tasks where colour is what matters
    /// (worse on pick_and_place: docs/experiments).
    pub recon_channels: usize,
    /// A reaching head and a "reached" head per stage, picked by the stage (the seed's network
    /// per stage). Off by default: each head then learns from a fraction of the data, and the
    /// reach ended further from the bottleneck (docs/experiments).
    pub per_stage_heads: bool,
    /// 0 = one more than the largest stage label in the dataset.
    pub stages: usize,
    pub epochs: usize,
    pub batch_size: usize,
    /// 0 = enough to see each frame about once per epoch.
    pub steps_per_epoch: usize,
    pub learning_rate: f64,
    pub weight_decay: f32,
    pub seed: u64,
    /// Input augmentation; the reconstruction target stays clean. Up to 3 pasted blobs by
    /// default (a denoising autoencoder): the keypoints learn to leave unseen objects alone.
    pub augment: AugmentConfig,
    /// Loss weights: reconstruction, reaching action, stage, reached.
    pub weights: [f32; 4],
    pub validation_fraction: f64,
}

impl Default for KeypointTrainConfig {
    fn default() -> Self {
        Self {
            dataset: PathBuf::new(),
            models: PathBuf::from(".cache/models"),
            name: "self-replay".into(),
            version: 0,
            image_size: 64,
            keypoints: 16,
            recon_size: 16,
            recon_channels: 1,
            per_stage_heads: false,
            stages: 0,
            epochs: 20,
            batch_size: 32,
            steps_per_epoch: 0,
            learning_rate: 1e-3,
            weight_decay: 1e-4,
            seed: 0,
            augment: AugmentConfig {
                patches: 3,
                ..AugmentConfig::default()
            },
            weights: [1.0, 1.0, 0.3, 0.3],
            validation_fraction: 0.1,
        }
    }
}

/// Held-out quality of the finished networks.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct KeypointMetrics {
    pub frames: usize,
    pub reconstruction_mse: f64,
    /// Normalised units, mean over the 6 motion components.
    pub action_mse: f64,
    pub stage_accuracy: f64,
    /// Mean of the accuracy on reached and on not-reached frames.
    pub reached_balanced_accuracy: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct KeypointReport {
    pub name: String,
    pub version: u32,
    pub dir: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub stages: usize,
    pub parameters: usize,
    pub epochs: usize,
    pub train_loss: Vec<f64>,
    pub validation: KeypointMetrics,
    pub frames_per_s: f64,
    pub wall_s: f64,
}

/// One frame ready for the network.
struct Sample {
    image: Vec<f32>,
    /// Reconstruction target in [0, 1], recon_channels · recon_size², channel-major.
    target: Vec<f32>,
    action: [f32; 7],
    stage: usize,
    reached: bool,
}

/// The reconstruction target: the (un-normalised) input averaged down to r × r, and to gray
/// when `channels` is 1 (else RGB, channel-major).
fn recon_target(image: &[f32], size: usize, r: usize, channels: usize) -> Vec<f32> {
    let f = size / r;
    let mut out = vec![0f32; channels * r * r];
    let share = if channels == 1 { 3.0 } else { 1.0 } * (f * f) as f32;
    for c in 0..3 {
        let o = if channels == 1 { 0 } else { c * r * r };
        for y in 0..size {
            for x in 0..size {
                let v = image[c * size * size + y * size + x] * IMAGE_STD[c] + IMAGE_MEAN[c];
                out[o + (y / f) * r + x / f] += v / share;
            }
        }
    }
    out
}

struct Batch {
    images: Tensor<4>,
    targets: Tensor<2>,
    actions: Tensor<2>,
    stage_onehot: Tensor<2>,
    reached: Tensor<2>,
}

fn batch(samples: &[&Sample], cfg: &KeypointTrainConfig, stages: usize, device: &Device) -> Batch {
    let (s, r, b) = (cfg.image_size as usize, cfg.recon_size, samples.len());
    // Each field of every sample, one after another, copied a slice at a time (an iterator
    // over cloned vectors goes element by element: ~1 ms a step for a batch of 32 images).
    let cat = |f: &dyn Fn(&Sample, &mut Vec<f32>)| {
        let mut out = Vec::new();
        for x in samples {
            f(x, &mut out);
        }
        out
    };
    Batch {
        images: data(
            cat(&|x, o| o.extend_from_slice(&x.image)),
            [b, 3, s, s],
            device,
        ),
        targets: data(
            cat(&|x, o| o.extend_from_slice(&x.target)),
            [b, cfg.recon_channels * r * r],
            device,
        ),
        actions: data(cat(&|x, o| o.extend_from_slice(&x.action)), [b, 7], device),
        stage_onehot: data(
            cat(&|x, o| o.extend((0..stages).map(|i| f32::from(u8::from(i == x.stage))))),
            [b, stages],
            device,
        ),
        reached: data(
            cat(&|x, o| o.push(f32::from(u8::from(x.reached)))),
            [b, 1],
            device,
        ),
    }
}

fn data<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// The weighted sum of the four losses; `pos_weight` balances the rare "reached" frames.
fn loss(model: &Dsae, b: Batch, w: &[f32; 4], pos_weight: f32) -> Tensor<1> {
    // Each stage's heads learn from that stage's frames only.
    let out = model.forward_with_stage(b.images, Some(b.stage_onehot.clone()));
    let recon = (out.reconstruction - b.targets).square().mean();
    let action = (out.action - b.actions).square().mean();
    let stage = (log_softmax(out.stage_logits, 1) * b.stage_onehot)
        .sum_dim(1)
        .mean()
        .neg();
    let z = out.reached_logit;
    let y = b.reached;
    let reached = (y.clone() * softplus(z.clone().neg(), 1.0) * pos_weight
        + (y.neg() + 1.0) * softplus(z, 1.0))
    .mean();
    recon * w[0] + action * w[1] + stage * w[2] + reached * w[3]
}

fn metrics(
    model: &Dsae,
    samples: &[&Sample],
    cfg: &KeypointTrainConfig,
    stages: usize,
) -> KeypointMetrics {
    let device = Device::default();
    let mut m = KeypointMetrics {
        frames: samples.len(),
        ..Default::default()
    };
    let (mut stage_ok, mut pos, mut pos_ok, mut neg, mut neg_ok) = (0, 0, 0, 0, 0);
    for chunk in samples.chunks(64) {
        let b = batch(chunk, cfg, stages, &device);
        let out = model.forward(b.images);
        let v = |t: Tensor<2>| -> Vec<f32> {
            t.into_data().convert::<f32>().try_to_vec().expect("f32")
        };
        let recon = v(out.reconstruction);
        let action = v(out.action);
        let logits = v(out.stage_logits);
        let reached = v(out.reached_logit);
        let rr = cfg.recon_channels * cfg.recon_size * cfg.recon_size;
        for (i, x) in chunk.iter().enumerate() {
            m.reconstruction_mse += recon[i * rr..(i + 1) * rr]
                .iter()
                .zip(&x.target)
                .map(|(p, t)| ((p - t) as f64).powi(2))
                .sum::<f64>()
                / rr as f64;
            m.action_mse += (0..6)
                .map(|k| ((action[i * 7 + k] - x.action[k]) as f64).powi(2))
                .sum::<f64>()
                / 6.0;
            let l = &logits[i * stages..(i + 1) * stages];
            let best = (0..stages)
                .max_by(|a, b| l[*a].total_cmp(&l[*b]))
                .unwrap_or(0);
            stage_ok += usize::from(best == x.stage);
            let said = reached[i] > 0.0;
            if x.reached {
                pos += 1;
                pos_ok += usize::from(said);
            } else {
                neg += 1;
                neg_ok += usize::from(!said);
            }
        }
    }
    let n = samples.len().max(1) as f64;
    m.reconstruction_mse /= n;
    m.action_mse /= n;
    m.stage_accuracy = stage_ok as f64 / n;
    let rate = |ok: usize, all: usize| {
        if all == 0 {
            1.0
        } else {
            ok as f64 / all as f64
        }
    };
    m.reached_balanced_accuracy = 0.5 * (rate(pos_ok, pos) + rate(neg_ok, neg));
    m
}

/// Trains, exports and registers Self-Replay's keypoint network: the frames (whole episodes
/// held out for validation), the epochs, the export with its manifest and keypoint figure.
pub fn run(
    cfg: &KeypointTrainConfig,
    cancel: &CancellationToken,
    mut on_progress: impl FnMut(Progress),
) -> Result<KeypointReport, TrainError> {
    let wall = Instant::now();
    check(cfg)?;
    let size = cfg.image_size as usize;
    let episodes = load_episodes(&cfg.dataset)?;
    let stages = if cfg.stages > 0 {
        cfg.stages
    } else {
        episodes
            .iter()
            .flat_map(|e| e.frames.iter())
            .map(|f| f.stage as usize + 1)
            .max()
            .unwrap_or(1)
    };
    let norm = Normalisation::from_episodes(&episodes);
    let prepared = data::prepare(&episodes, &norm, cfg.image_size)?;
    let (train, val) = samples(&prepared, cfg, stages)?;
    let steps_per_epoch = if cfg.steps_per_epoch > 0 {
        cfg.steps_per_epoch
    } else {
        train.len().div_ceil(cfg.batch_size).max(1)
    };

    let device = Device::default().autodiff();
    device.seed(cfg.seed);
    let dcfg = DsaeConfig {
        image_size: size,
        keypoints: cfg.keypoints,
        stages,
        recon_size: cfg.recon_size,
        recon_channels: cfg.recon_channels,
        per_stage_heads: cfg.per_stage_heads,
    };
    let mut model = Dsae::new(&dcfg, &device);
    let mut optim = crate::adamw::AdamW::new(cfg.weight_decay).init();
    let parameters = model.num_params();
    on_progress(Progress::Started {
        episodes: prepared.len(),
        frames: train.len() + val.len(),
        validation_episodes: val.len(),
        steps_per_epoch,
        epochs: cfg.epochs,
        resumed_from_epoch: 0,
        parameters,
    });
    let positives = train.iter().filter(|s| s.reached).count().max(1);
    // Partly balanced: the full ratio (~15 on Self-Replay data) made "reached" fire far from
    // the bottleneck; its square root keeps recall without that.
    let pos_weight = ((train.len() - positives) as f32 / positives as f32)
        .sqrt()
        .clamp(1.0, 5.0);
    let epoch_steps = EpochSteps {
        cfg,
        train: &train,
        stages,
        pos_weight,
        device: &device,
        cancel,
    };
    let mut train_loss = vec![];
    let mut train_s = 0.0;
    for epoch in 1..=cfg.epochs {
        let t0 = Instant::now();
        let sum;
        (model, sum) =
            epoch_steps.run(epoch, steps_per_epoch, model, &mut optim, &mut on_progress)?;
        let dt = t0.elapsed().as_secs_f64();
        train_s += dt;
        let tl = sum / steps_per_epoch as f64;
        train_loss.push(tl);
        on_progress(Progress::Epoch {
            epoch,
            epochs: cfg.epochs,
            train_loss: tl,
            validation_loss: None,
            frames_per_s: (steps_per_epoch * cfg.batch_size) as f64 / dt.max(1e-9),
            eta_s: dt * (cfg.epochs - epoch) as f64,
        });
    }
    let seen = cfg.epochs * steps_per_epoch * cfg.batch_size;
    let inference = model.valid();
    let held: Vec<&Sample> = if val.is_empty() {
        train.iter().collect()
    } else {
        val.iter().collect()
    };
    let validation = metrics(&inference, &held, cfg, stages);
    let onnx = export::export_dsae(&inference, size, stages);
    let (version, dir) = version_dir(&cfg.models, &cfg.name, cfg.version)?;
    let report = KeypointReport {
        name: cfg.name.clone(),
        version,
        dir: dir.clone(),
        episodes: prepared.len(),
        frames: train.len() + val.len(),
        stages,
        parameters,
        epochs: cfg.epochs,
        train_loss,
        validation,
        frames_per_s: seen as f64 / train_s.max(1e-9),
        wall_s: wall.elapsed().as_secs_f64(),
    };
    let picture = keypoint_figure(&inference, &held, cfg, stages);
    register_keypoints(cfg, &report, &onnx, &norm, &picture, inference)?;
    on_progress(Progress::Finished {
        version,
        dir: dir.clone(),
    });
    Ok(report)
}

/// Registers the trained network as `report.dir`: the graph, its manifest, the report, the
/// config, the loss plot, the keypoint figure and the weights.
fn register_keypoints(
    cfg: &KeypointTrainConfig,
    report: &KeypointReport,
    onnx: &[u8],
    norm: &Normalisation,
    picture: &[u8],
    inference: Dsae,
) -> Result<(), TrainError> {
    let manifest = keypoint_manifest(cfg, report, onnx, norm);
    let loss_plot = crate::report::loss_plot(&report.train_loss, &[])
        .map_err(|e| TrainError::Io(e.to_string()))?;
    let version_files = VersionFiles {
        onnx,
        manifest: &manifest,
        report,
        config: cfg,
        loss_plot: &loss_plot,
        extra: &[("keypoints.png", picture)],
    };
    version_files.register(&report.dir, |staging| {
        inference
            .save_file(staging.join("weights.bpk"))
            .map_err(|e| TrainError::Io(format!("weights: {e:?}")))
    })
}

/// The sizes and counts a keypoint network can be built with.
fn check(cfg: &KeypointTrainConfig) -> Result<(), TrainError> {
    let size = cfg.image_size as usize;
    if size == 0
        || cfg.recon_size == 0
        || !size.is_multiple_of(cfg.recon_size)
        || !size.is_multiple_of(2)
    {
        return Err(TrainError::BadInput(format!(
            "image_size {size} must be even and a multiple of recon_size {}",
            cfg.recon_size
        )));
    }
    if cfg.recon_channels != 1 && cfg.recon_channels != 3 {
        return Err(TrainError::BadInput(format!(
            "recon_channels must be 1 (grayscale) or 3 (RGB), not {}",
            cfg.recon_channels
        )));
    }
    if cfg.keypoints == 0 || cfg.epochs == 0 || cfg.batch_size == 0 {
        return Err(TrainError::BadInput(
            "keypoints, epochs and batch_size must be positive".into(),
        ));
    }
    Ok(())
}

/// Every frame as a training sample with its reconstruction target; every k-th episode held
/// out whole (validation frames are then unseen poses).
fn samples(
    prepared: &[data::PreparedEpisode],
    cfg: &KeypointTrainConfig,
    stages: usize,
) -> Result<(Vec<Sample>, Vec<Sample>), TrainError> {
    let size = cfg.image_size as usize;
    let px = 3 * size * size;
    let every = if cfg.validation_fraction > 0.0 && prepared.len() >= 4 {
        (1.0 / cfg.validation_fraction).round().max(2.0) as usize
    } else {
        usize::MAX
    };
    let (mut train, mut val) = (vec![], vec![]);
    for (ei, e) in prepared.iter().enumerate() {
        for t in 0..e.len {
            let image = e.images[t * px..(t + 1) * px].to_vec();
            let stage = e.stage[t] as usize;
            if stage >= stages {
                return Err(TrainError::BadInput(format!(
                    "episode {ei}: stage label {stage} but the network has {stages} stages"
                )));
            }
            let s = Sample {
                target: recon_target(&image, size, cfg.recon_size, cfg.recon_channels),
                image,
                action: std::array::from_fn(|k| e.action[t * 7 + k]),
                stage,
                reached: e.reached[t],
            };
            if every != usize::MAX && ei % every == every - 1 {
                val.push(s);
            } else {
                train.push(s);
            }
        }
    }
    if train.is_empty() {
        return Err(TrainError::BadInput("no training frames".into()));
    }
    Ok((train, val))
}

/// One epoch's AdamW steps on random augmented samples.
struct EpochSteps<'a> {
    cfg: &'a KeypointTrainConfig,
    train: &'a [Sample],
    stages: usize,
    pos_weight: f32,
    device: &'a Device,
    cancel: &'a CancellationToken,
}

impl EpochSteps<'_> {
    /// Runs `steps` steps of epoch `epoch`; returns the model and the sum of the losses.
    fn run(
        &self,
        epoch: usize,
        steps: usize,
        mut model: Dsae,
        optim: &mut burn::optim::ModuleOptimizer,
        on_progress: &mut impl FnMut(Progress),
    ) -> Result<(Dsae, f64), TrainError> {
        let (cfg, train) = (self.cfg, self.train);
        let size = cfg.image_size as usize;
        let mut rng =
            ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(7_919).wrapping_add(epoch as u64));
        let mut sum = 0.0;
        for step in 0..steps {
            if self.cancel.is_cancelled() {
                return Err(TrainError::Cancelled);
            }
            // Augmented inputs, clean reconstruction targets: the keypoints must ignore the
            // lighting and noise they are shown.
            let picked: Vec<Sample> = (0..cfg.batch_size)
                .map(|_| {
                    let s = &train[rng.random_range(0..train.len())];
                    Sample {
                        image: if cfg.augment.enabled {
                            data::augment(&s.image, size, &cfg.augment, &mut rng)
                        } else {
                            s.image.clone()
                        },
                        target: s.target.clone(),
                        action: s.action,
                        stage: s.stage,
                        reached: s.reached,
                    }
                })
                .collect();
            let refs: Vec<&Sample> = picked.iter().collect();
            let l = loss(
                &model,
                batch(&refs, cfg, self.stages, self.device),
                &cfg.weights,
                self.pos_weight,
            );
            let v;
            (model, v) = optimizer_step(model, l, optim, cfg.learning_rate, (epoch, step))?;
            sum += v;
            on_progress(Progress::Step {
                epoch,
                step,
                loss: v,
            });
        }
        Ok((model, sum))
    }
}

/// The keypoint network's manifest (kind `self_replay`: action, stage, reached, keypoints and
/// reconstruction outputs).
fn keypoint_manifest(
    cfg: &KeypointTrainConfig,
    report: &KeypointReport,
    onnx: &[u8],
    norm: &Normalisation,
) -> PolicyManifest {
    let stages = report.stages;
    PolicyManifest {
        name: cfg.name.clone(),
        version: report.version,
        kind: "self_replay".into(),
        description: format!(
            "Self-Replay keypoint network ({} keypoints, {stages} stages), {} episodes / {} frames, {} epochs",
            cfg.keypoints, report.episodes, report.frames, cfg.epochs
        ),
        file: "policy.onnx".into(),
        sha256: hex(&Sha256::digest(onnx)),
        image: manifest::ImageInput {
            input: names::IMAGE.into(),
            size: cfg.image_size,
            resize: cfg.image_size,
            mean: IMAGE_MEAN,
            std: IMAGE_STD,
        },
        wrench: None,
        state: vec![],
        action: manifest::ActionOutput {
            output: names::ACTION.into(),
            min: norm.action.min,
            max: norm.action.max,
            gripper_threshold: 0.5,
        },
        self_replay: Some(SelfReplayOutputs {
            keypoints: names::KEYPOINTS.into(),
            stage: names::STAGE.into(),
            reached: names::REACHED.into(),
            reconstruction: names::RECONSTRUCTION.into(),
            stages: stages as u32,
            keypoint_count: cfg.keypoints as u32,
            recon_size: cfg.recon_size as u32,
            recon_channels: cfg.recon_channels as u32,
        }),
    }
}

/// Training throughput of the keypoint network (frames/s and s/step for one AdamW step on a
/// batch of synthetic frames, the step [`run`] takes).
pub fn throughput(
    dcfg: &DsaeConfig,
    batch_size: usize,
    steps: usize,
) -> Result<crate::bench::Throughput, TrainError> {
    let device = Device::default().autodiff();
    device.seed(0);
    let cfg = KeypointTrainConfig {
        image_size: dcfg.image_size as u32,
        keypoints: dcfg.keypoints,
        recon_size: dcfg.recon_size,
        recon_channels: dcfg.recon_channels,
        ..Default::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let size = dcfg.image_size;
    let samples: Vec<Sample> = (0..batch_size)
        .map(|i| {
            let image: Vec<f32> = (0..3 * size * size)
                .map(|_| rng.random_range(-2.0..2.0))
                .collect();
            Sample {
                target: recon_target(&image, size, dcfg.recon_size, dcfg.recon_channels),
                image,
                action: [0.1; 7],
                stage: i % dcfg.stages,
                reached: i % 5 == 0,
            }
        })
        .collect();
    let refs: Vec<&Sample> = samples.iter().collect();
    let model = Dsae::new(dcfg, &device);
    let mut optim = crate::adamw::AdamW::default().init();
    let step = |model: Dsae| {
        let b = batch(&refs, &cfg, dcfg.stages, &device);
        let l = loss(&model, b, &cfg.weights, 4.0);
        Ok(optimizer_step(model, l, &mut optim, 1e-3, (0, 0))?.0)
    };
    let (model, dt) = crate::bench::seconds_per_step(model, steps, step)?;
    Ok(crate::bench::Throughput {
        batch: batch_size,
        seq: 1,
        frames_per_s: batch_size as f64 / dt,
        seconds_per_step: dt,
        parameters: model.num_params(),
        phases: None,
    })
}

/// The seed's Figure 8 for up to four held-out frames, one row each: the input image, the
/// network's reconstruction, and the image with its keypoints (one colour per keypoint).
fn keypoint_figure(
    model: &Dsae,
    samples: &[&Sample],
    cfg: &KeypointTrainConfig,
    stages: usize,
) -> Vec<u8> {
    let size = cfg.image_size as usize;
    let rows: Vec<&Sample> = (0..4.min(samples.len()))
        .map(|i| samples[i * samples.len() / 4.min(samples.len())])
        .collect();
    let scale = 4;
    let cell = size * scale;
    let (w, h) = (3 * cell + 4 * 4, rows.len().max(1) * (cell + 4) + 4);
    let mut img = vec![255u8; w * h * 3];
    if rows.is_empty() {
        return miles::codec::encode_png(&img, w as u32, h as u32);
    }
    let out = model.forward(batch(&rows, cfg, stages, &Device::default()).images);
    let recon: Vec<f32> = out
        .reconstruction
        .into_data()
        .convert::<f32>()
        .try_to_vec()
        .expect("f32");
    let kp: Vec<f32> = out
        .keypoints
        .into_data()
        .convert::<f32>()
        .try_to_vec()
        .expect("f32");
    let k = cfg.keypoints;
    let (r, ch) = (cfg.recon_size, cfg.recon_channels);
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        if x < w && y < h {
            img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
        }
    };
    for (row, s) in rows.iter().enumerate() {
        let y0 = 4 + row * (cell + 4);
        let rgb = |x: usize, y: usize| -> [u8; 3] {
            std::array::from_fn(|c| {
                let v = s.image[c * size * size + y * size + x] * IMAGE_STD[c] + IMAGE_MEAN[c];
                (v.clamp(0.0, 1.0) * 255.0) as u8
            })
        };
        for y in 0..cell {
            for x in 0..cell {
                let c = rgb(x / scale, y / scale);
                put(4 + x, y0 + y, c);
                put(4 + 2 * (cell + 4) + x, y0 + y, c);
                let at = (y * r / cell) * r + x * r / cell;
                let base = row * ch * r * r;
                let rc: [u8; 3] = std::array::from_fn(|c| {
                    let v = recon[base + (c % ch) * r * r + at];
                    (v.clamp(0.0, 1.0) * 255.0) as u8
                });
                put(4 + cell + 4 + x, y0 + y, rc);
            }
        }
        for j in 0..k {
            let (kx, ky) = (kp[row * 2 * k + j], kp[row * 2 * k + k + j]);
            let px = ((kx + 1.0) / 2.0 * cell as f32) as i64;
            let py = ((ky + 1.0) / 2.0 * cell as f32) as i64;
            let hue = j as f32 / k as f32;
            let c = hue_rgb(hue);
            for dy in -3i64..=3 {
                for dx in -3i64..=3 {
                    if dx * dx + dy * dy <= 9 {
                        let (x, y) = (px + dx, py + dy);
                        if (0..cell as i64).contains(&x) && (0..cell as i64).contains(&y) {
                            put(4 + 2 * (cell + 4) + x as usize, y0 + y as usize, c);
                        }
                    }
                }
            }
        }
    }
    miles::codec::encode_png(&img, w as u32, h as u32)
}

fn hue_rgb(h: f32) -> [u8; 3] {
    let f = |n: f32| {
        let k = (n + h * 6.0) % 6.0;
        let v = 1.0 - (k.min(4.0 - k).clamp(0.0, 1.0));
        (v * 255.0) as u8
    };
    [f(5.0), f(3.0), f(1.0)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reconstruction_target_is_the_image_downsampled_in_gray_or_colour() {
        let size = 8;
        // Un-normalised: red channel 1.0 on the left half, green 1.0 everywhere, blue 0.
        let mut img = vec![0f32; 3 * size * size];
        for c in 0..3 {
            for y in 0..size {
                for x in 0..size {
                    let v: f32 = match c {
                        0 if x < size / 2 => 1.0,
                        1 => 1.0,
                        _ => 0.0,
                    };
                    img[c * size * size + y * size + x] = (v - IMAGE_MEAN[c]) / IMAGE_STD[c];
                }
            }
        }
        let g = recon_target(&img, size, 2, 1);
        assert_eq!(g.len(), 4);
        assert!(
            (g[0] - 2.0 / 3.0).abs() < 1e-5 && (g[1] - 1.0 / 3.0).abs() < 1e-5,
            "{g:?}"
        );
        let rgb = recon_target(&img, size, 2, 3);
        assert_eq!(rgb.len(), 12);
        // Red: left 1, right 0; green: 1; blue: 0 (channel-major, rows of 2).
        assert!(
            (rgb[0] - 1.0).abs() < 1e-5 && rgb[1].abs() < 1e-5,
            "{rgb:?}"
        );
        assert!(rgb[4..8].iter().all(|v| (v - 1.0).abs() < 1e-5));
        assert!(rgb[8..].iter().all(|v| v.abs() < 1e-5));
    }

    #[test]
    fn hues_are_distinct() {
        assert_ne!(hue_rgb(0.0), hue_rgb(0.5));
    }
}

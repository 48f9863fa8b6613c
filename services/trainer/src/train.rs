//! Training as a job (MILES Algorithm 7): read a dataset, fit the BC policy by MSE on normalised
//! actions with AdamW, checkpoint every epoch, resume after a crash, stop on cancellation, and
//! register the exported ONNX model + manifest + report where the perception service finds it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use miles::dataset::{Episode, validate_episodes};
use miles_store::{DatasetStore, write_atomic};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tokio_util::sync::CancellationToken;

use crate::TrainError;
use crate::data::{self, AugmentConfig, Normalisation, PreparedEpisode};
use crate::export::{self, names};
use crate::nets::{Architecture, BcPolicy, PolicyConfig};
use crate::report;
use miles::manifest::{self, PolicyManifest};

/// Everything a training job needs; serialised into the checkpoint so a resume can check it is
/// continuing the same job.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct TrainConfig {
    /// The dataset directory (see `miles::store`).
    pub dataset: PathBuf,
    /// The models root; the policy lands in `<models>/policies/<name>/<version>/`.
    pub models: PathBuf,
    pub name: String,
    /// 0 = one past the newest registered version.
    pub version: u32,
    pub architecture: Architecture,
    pub image_size: u32,
    pub epochs: usize,
    pub batch_size: usize,
    pub seq_len: usize,
    /// Optimiser steps per epoch; 0 = enough to see each frame about once.
    pub steps_per_epoch: usize,
    pub learning_rate: f64,
    pub weight_decay: f32,
    pub seed: u64,
    pub augment: AugmentConfig,
    /// Checkpoints live here; empty = `<dataset>/../checkpoints/<name>`.
    pub work_dir: PathBuf,
    /// Fraction of episodes held out for validation (at least one episode when there are ≥ 4).
    pub validation_fraction: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            dataset: PathBuf::new(),
            models: PathBuf::from(".cache/models"),
            name: "policy".into(),
            version: 0,
            architecture: Architecture::Compact,
            image_size: 64,
            epochs: 20,
            batch_size: 16,
            seq_len: 8,
            steps_per_epoch: 0,
            learning_rate: 1e-3,
            weight_decay: 1e-4,
            seed: 0,
            augment: AugmentConfig::default(),
            work_dir: PathBuf::new(),
            validation_fraction: 0.1,
        }
    }
}

impl TrainConfig {
    pub fn work_dir(&self) -> PathBuf {
        if self.work_dir.as_os_str().is_empty() {
            let parent = self.dataset.parent().unwrap_or(Path::new("."));
            parent.join("checkpoints").join(&self.name)
        } else {
            self.work_dir.clone()
        }
    }

    fn check(&self) -> Result<(), TrainError> {
        let bad = |m: String| Err(TrainError::BadInput(m));
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_".contains(c))
        {
            return bad(format!(
                "policy name {:?} must be non-empty [A-Za-z0-9_-]",
                self.name
            ));
        }
        if !(16..=256).contains(&self.image_size) || !self.image_size.is_multiple_of(16) {
            return bad(format!(
                "image_size {} must be a multiple of 16 in 16..=256",
                self.image_size
            ));
        }
        if self.architecture == Architecture::Compact && !self.image_size.is_multiple_of(32) {
            return bad(format!(
                "image_size {} must be a multiple of 32 for the compact CNN (its last map, a 16th \
                 of the image on a side, is averaged into 2 × 2 cells)",
                self.image_size
            ));
        }
        if self.epochs == 0 || self.batch_size == 0 || self.seq_len == 0 {
            return bad("epochs, batch_size and seq_len must be positive".into());
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad(format!(
                "learning_rate {} must be positive",
                self.learning_rate
            ));
        }
        Ok(())
    }
}

/// What a running job reports (the library's type, shared with the orchestrator that reads it).
pub use miles::progress::TrainingProgress as Progress;

/// The outcome of a finished job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainReport {
    pub name: String,
    pub version: u32,
    pub architecture: Architecture,
    pub dir: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub parameters: usize,
    pub epochs: usize,
    pub train_loss: Vec<f64>,
    pub validation_loss: Vec<Option<f64>>,
    /// Per action component (tx ty tz rx ry rz gripper), normalised units, on validation
    /// episodes (or training ones when none are held out).
    pub final_component_mse: [f64; 7],
    pub frames_per_s: f64,
    pub wall_s: f64,
    pub resumed_from_epoch: usize,
    pub seed: u64,
}

#[derive(Debug, Serialize, Deserialize)]
struct CheckpointState {
    config: TrainConfig,
    /// The last completed epoch (1-based).
    epoch: usize,
    train_loss: Vec<f64>,
    validation_loss: Vec<Option<f64>>,
    frames_seen: u64,
    train_seconds: f64,
}

pub fn load_episodes(dataset: &Path) -> Result<Vec<Episode>, TrainError> {
    if !dataset.join("meta/info.json").exists() {
        return Err(TrainError::BadInput(format!(
            "{} is not a dataset (no meta/info.json)",
            dataset.display()
        )));
    }
    let store = DatasetStore::open_read_only(dataset)?;
    let episodes = store.read_all()?;
    validate_episodes(&episodes).map_err(|e| TrainError::BadInput(e.to_string()))?;
    Ok(episodes)
}

/// Evenly spaced episodes for validation: `fraction` of them, at least one when there are four
/// or more, none for fewer (every episode is needed for training then).
fn split(n: usize, fraction: f64) -> Vec<bool> {
    if n < 4 || fraction <= 0.0 {
        return vec![false; n];
    }
    let count = ((n as f64 * fraction).round() as usize).clamp(1, n / 2);
    let mut out = vec![false; n];
    for k in 0..count {
        out[(k * n + n - 1) / count] = true;
    }
    out
}

/// A host batch into tensors on `device`, its buffers moved, not copied, into the tensor data
/// (the one copy left is the device's own).
pub fn to_tensors(
    b: data::Batch,
    size: usize,
    device: &Device,
) -> (Tensor<5>, Tensor<3>, Tensor<3>, Tensor<2>) {
    let (n, t) = (b.b, b.t);
    let images = Tensor::<5>::from_data(TensorData::new(b.images, [n, t, 3, size, size]), device);
    let wrench = Tensor::<3>::from_data(TensorData::new(b.wrench, [n, t, 6]), device);
    let action = Tensor::<3>::from_data(TensorData::new(b.action, [n, t, 7]), device);
    let mask = Tensor::<2>::from_data(TensorData::new(b.mask, [n, t]), device);
    (images, wrench, action, mask)
}

/// Masked MSE over every action component; also the per-component sums for metrics.
pub fn masked_mse(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<2>) -> Tensor<1> {
    let err = (pred - target).square(); // [b, t, 7]
    let m = mask.unsqueeze_dim::<3>(2);
    let denom = m.clone().sum().into_scalar::<f32>().max(1.0) * 7.0;
    (err * m).sum().div_scalar(denom)
}

fn next_version(models: &Path, name: &str) -> u32 {
    std::fs::read_dir(models.join("policies").join(name))
        .map(|rd| {
            rd.filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
                .max()
                .unwrap_or(0)
        })
        .unwrap_or(0)
        + 1
}

/// Validation loss and per-component MSE over whole episodes (every window, no augmentation).
fn evaluate(
    model: &BcPolicy,
    eps: &[&PreparedEpisode],
    cfg: &TrainConfig,
    device: &Device,
) -> (f64, [f64; 7]) {
    let size = cfg.image_size as usize;
    let px = 3 * size * size;
    let mut sums = [0f64; 7];
    let mut n = 0usize;
    for e in eps {
        // One sequence per episode, run in chunks so memory stays bounded; state carried over.
        let mut state = None;
        let mut start = 0;
        while start < e.len {
            let t = (e.len - start).min(64);
            let images = Tensor::<5>::from_data(
                TensorData::new(
                    e.images[start * px..(start + t) * px].to_vec(),
                    [1, t, 3, size, size],
                ),
                device,
            );
            let wrench = Tensor::<3>::from_data(
                TensorData::new(e.wrench[start * 6..(start + t) * 6].to_vec(), [1, t, 6]),
                device,
            );
            let (pred, s) = model.forward(images, wrench, state);
            state = Some(s);
            let pred: Vec<f32> = pred.into_data().convert::<f32>().try_to_vec().expect("f32");
            for (k, p) in pred.iter().enumerate() {
                let target = e.action[start * 7 + k];
                sums[k % 7] += ((p - target) as f64).powi(2);
            }
            n += t;
            start += t;
        }
    }
    let per: [f64; 7] = std::array::from_fn(|i| sums[i] / n.max(1) as f64);
    (per.iter().sum::<f64>() / 7.0, per)
}

/// Runs a training job to completion (or cancellation), reporting progress to `on_progress`:
/// the data, the network (resumed from the job's last checkpoint), the epochs, the export.
pub fn run(
    cfg: &TrainConfig,
    cancel: &CancellationToken,
    mut on_progress: impl FnMut(Progress),
) -> Result<TrainReport, TrainError> {
    cfg.check()?;
    let wall = Instant::now();
    let episodes = load_episodes(&cfg.dataset)?;
    let norm = Normalisation::from_episodes(&episodes);
    let prepared = data::prepare(&episodes, &norm, cfg.image_size)?;
    let (train, val) = split_episodes(&prepared, cfg.validation_fraction);
    let frames: usize = prepared.iter().map(|e| e.len).sum();
    let train_frames: usize = train.iter().map(|e| e.len).sum();
    let steps_per_epoch = if cfg.steps_per_epoch > 0 {
        cfg.steps_per_epoch
    } else {
        train_frames.div_ceil(cfg.batch_size * cfg.seq_len).max(1)
    };

    let device = Device::default().autodiff();
    device.seed(cfg.seed);
    let pcfg = PolicyConfig::new(cfg.architecture, cfg.image_size as usize);
    let model = BcPolicy::new(&pcfg, &device);
    let optim = crate::adamw::AdamW::new(cfg.weight_decay).init();
    let work = cfg.work_dir();
    std::fs::create_dir_all(&work)
        .map_err(|e| TrainError::Io(format!("{}: {e}", work.display())))?;
    let (mut model, mut optim, mut history) = resume_from_checkpoint(cfg, &work, model, optim)?;
    let parameters = model.num_params();
    let resumed_from_epoch = history.epoch;
    on_progress(Progress::Started {
        episodes: prepared.len(),
        frames,
        validation_episodes: val.len(),
        steps_per_epoch,
        epochs: cfg.epochs,
        resumed_from_epoch,
        parameters,
    });

    for epoch in resumed_from_epoch + 1..=cfg.epochs {
        let t0 = Instant::now();
        let epoch_steps = EpochSteps {
            cfg,
            train: &train,
            device: &device,
            cancel,
        };
        let loss_sum;
        (model, loss_sum) =
            epoch_steps.run(epoch, steps_per_epoch, model, &mut optim, &mut on_progress)?;
        let dt = t0.elapsed().as_secs_f64();
        let tl = loss_sum / steps_per_epoch as f64;
        let vl = (!val.is_empty())
            .then(|| evaluate(&model.valid(), &val, cfg, &device.clone().inner()).0);
        history.epoch = epoch;
        history.train_loss.push(tl);
        history.validation_loss.push(vl);
        history.frames_seen += (steps_per_epoch * cfg.batch_size * cfg.seq_len) as u64;
        history.train_seconds += dt;
        let fps = (steps_per_epoch * cfg.batch_size * cfg.seq_len) as f64 / dt.max(1e-9);
        on_progress(Progress::Epoch {
            epoch,
            epochs: cfg.epochs,
            train_loss: tl,
            validation_loss: vl,
            frames_per_s: fps,
            eta_s: dt * (cfg.epochs - epoch) as f64,
        });
        save_checkpoint(&work, &model, &optim, &history, cfg)?;
        on_progress(Progress::Checkpoint {
            epoch,
            path: work.clone(),
        });
    }

    let inference = model.valid();
    let eval_eps = if val.is_empty() { &train } else { &val };
    let (_, component_mse) = evaluate(&inference, eval_eps, cfg, &device.clone().inner());
    let onnx = export::export_policy(&inference, cfg.image_size as usize);
    let (version, dir) = version_dir(&cfg.models, &cfg.name, cfg.version)?;
    let report = TrainReport {
        name: cfg.name.clone(),
        version,
        architecture: cfg.architecture,
        dir: dir.clone(),
        episodes: prepared.len(),
        frames,
        parameters,
        epochs: cfg.epochs,
        train_loss: history.train_loss,
        validation_loss: history.validation_loss,
        final_component_mse: component_mse,
        frames_per_s: history.frames_seen as f64 / history.train_seconds.max(1e-9),
        wall_s: wall.elapsed().as_secs_f64(),
        resumed_from_epoch,
        seed: cfg.seed,
    };
    register_policy(cfg, &report, &onnx, &norm, pcfg.hidden, inference)?;
    // The job is done: its checkpoint is no longer a resume point.
    let _ = std::fs::remove_file(work.join("state.json"));
    on_progress(Progress::Finished {
        version,
        dir: dir.clone(),
    });
    Ok(report)
}

/// Registers the trained policy as `report.dir`: the graph, its manifest, the report, the
/// config, the loss plot and the weights.
fn register_policy(
    cfg: &TrainConfig,
    report: &TrainReport,
    onnx: &[u8],
    norm: &Normalisation,
    hidden: usize,
    inference: BcPolicy,
) -> Result<(), TrainError> {
    let manifest = policy_manifest(cfg, report, onnx, norm, hidden);
    let loss_plot = report::loss_plot(&report.train_loss, &report.validation_loss)
        .map_err(|e| TrainError::Io(e.to_string()))?;
    let version_files = VersionFiles {
        onnx,
        manifest: &manifest,
        report,
        config: cfg,
        loss_plot: &loss_plot,
        extra: &[],
    };
    version_files.register(&report.dir, |staging| {
        inference
            .save_file(staging.join("weights.bpk"))
            .map_err(|e| TrainError::Io(format!("weights: {e:?}")))
    })
}

/// Training and validation episodes (`validation_fraction` of them, evenly spaced).
fn split_episodes(
    prepared: &[PreparedEpisode],
    fraction: f64,
) -> (Vec<&PreparedEpisode>, Vec<&PreparedEpisode>) {
    let is_val = split(prepared.len(), fraction);
    let (val, train): (Vec<_>, Vec<_>) = prepared.iter().zip(&is_val).partition(|(_, v)| **v);
    (
        train.into_iter().map(|(e, _)| e).collect(),
        val.into_iter().map(|(e, _)| e).collect(),
    )
}

/// Where a job stands after its completed epochs: what the checkpoint's `state.json` holds.
#[derive(Debug, Clone, Default)]
struct History {
    /// The last completed epoch (0 before the first).
    epoch: usize,
    train_loss: Vec<f64>,
    validation_loss: Vec<Option<f64>>,
    frames_seen: u64,
    train_seconds: f64,
}

type Optimizer = burn::optim::ModuleOptimizer;

/// Resumes from the last completed epoch of the same job (same config); a checkpoint of
/// another configuration is ignored and the job starts over.
fn resume_from_checkpoint(
    cfg: &TrainConfig,
    work: &Path,
    model: BcPolicy,
    optim: Optimizer,
) -> Result<(BcPolicy, Optimizer, History), TrainError> {
    let state_path = work.join("state.json");
    let Ok(text) = std::fs::read_to_string(&state_path) else {
        return Ok((model, optim, History::default()));
    };
    let st: CheckpointState = serde_json::from_str(&text)
        .map_err(|e| TrainError::Io(format!("{}: {e}", state_path.display())))?;
    if st.config != *cfg {
        tracing::warn!(
            "checkpoint in {} is for another configuration; starting over",
            work.display()
        );
        return Ok((model, optim, History::default()));
    }
    let model = model
        .try_load_file(work.join("model.bpk"))
        .map_err(|e| TrainError::Io(format!("checkpoint model: {e:?}")))?;
    let bytes = std::fs::read(work.join("optimizer.bin"))
        .map_err(|e| TrainError::Io(format!("checkpoint optimizer: {e}")))?;
    let optim = optim
        .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| TrainError::Io(format!("checkpoint optimizer: {e:?}")))?;
    tracing::info!(epoch = st.epoch, "resuming from checkpoint");
    let history = History {
        epoch: st.epoch,
        train_loss: st.train_loss,
        validation_loss: st.validation_loss,
        frames_seen: st.frames_seen,
        train_seconds: st.train_seconds,
    };
    Ok((model, optim, history))
}

/// One epoch's AdamW steps over random windows of the training episodes.
struct EpochSteps<'a> {
    cfg: &'a TrainConfig,
    train: &'a [&'a PreparedEpisode],
    device: &'a Device,
    cancel: &'a CancellationToken,
}

impl EpochSteps<'_> {
    /// Runs `steps` steps of epoch `epoch`; returns the model and the sum of the losses.
    fn run(
        &self,
        epoch: usize,
        steps: usize,
        mut model: BcPolicy,
        optim: &mut Optimizer,
        on_progress: &mut impl FnMut(Progress),
    ) -> Result<(BcPolicy, f64), TrainError> {
        let cfg = self.cfg;
        let size = cfg.image_size as usize;
        // One RNG stream per epoch, so a resumed job draws exactly what the uninterrupted one would.
        let mut rng =
            ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64));
        let mut loss_sum = 0.0;
        for step in 0..steps {
            if self.cancel.is_cancelled() {
                return Err(TrainError::Cancelled);
            }
            let batch = data::sample_batch(
                self.train,
                cfg.batch_size,
                cfg.seq_len,
                size,
                &cfg.augment,
                &mut rng,
            );
            let (images, wrench, action, mask) = to_tensors(batch, size, self.device);
            let (pred, _) = model.forward(images, wrench, None);
            let loss = masked_mse(pred, action, mask);
            let l;
            (model, l) = optimizer_step(model, loss, optim, cfg.learning_rate, (epoch, step))?;
            loss_sum += l;
            on_progress(Progress::Step {
                epoch,
                step,
                loss: l,
            });
        }
        Ok((model, loss_sum))
    }
}

/// One optimiser step on `loss` at (epoch, step): the model updated and the loss's value; a
/// loss that is not finite stops the job as diverged.
pub(crate) fn optimizer_step<M: Module>(
    model: M,
    loss: Tensor<1>,
    optim: &mut Optimizer,
    learning_rate: f64,
    (epoch, step): (usize, usize),
) -> Result<(M, f64), TrainError> {
    let l = loss.clone().into_scalar::<f32>() as f64;
    if !l.is_finite() {
        return Err(TrainError::Diverged { epoch, step });
    }
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    Ok((optim.step(learning_rate, model, grads), l))
}

/// Checkpoint: weights and optimiser first, the state file that names the epoch last.
fn save_checkpoint(
    work: &Path,
    model: &BcPolicy,
    optim: &Optimizer,
    history: &History,
    cfg: &TrainConfig,
) -> Result<(), TrainError> {
    let tmp_model = work.join(".model.bpk.tmp");
    model
        .clone()
        .save_file(&tmp_model)
        .map_err(|e| TrainError::Io(format!("checkpoint: {e:?}")))?;
    std::fs::rename(&tmp_model, work.join("model.bpk"))
        .map_err(|e| TrainError::Io(e.to_string()))?;
    let ob = optim
        .clone()
        .into_bytes()
        .map_err(|e| TrainError::Io(format!("checkpoint: {e:?}")))?;
    write_atomic(&work.join("optimizer.bin"), &ob)?;
    let st = CheckpointState {
        config: cfg.clone(),
        epoch: history.epoch,
        train_loss: history.train_loss.clone(),
        validation_loss: history.validation_loss.clone(),
        frames_seen: history.frames_seen,
        train_seconds: history.train_seconds,
    };
    write_atomic(
        &work.join("state.json"),
        serde_json::to_string_pretty(&st).expect("state").as_bytes(),
    )?;
    Ok(())
}

/// The BC policy's manifest: how the perception service feeds and reads the exported graph.
fn policy_manifest(
    cfg: &TrainConfig,
    report: &TrainReport,
    onnx: &[u8],
    norm: &Normalisation,
    hidden: usize,
) -> PolicyManifest {
    PolicyManifest {
        name: cfg.name.clone(),
        version: report.version,
        kind: "policy".into(),
        description: format!(
            "MILES BC policy ({}), {} episodes / {} frames, {} epochs, seed {}",
            cfg.architecture.name(),
            report.episodes,
            report.frames,
            cfg.epochs,
            cfg.seed
        ),
        file: "policy.onnx".into(),
        sha256: hex(&Sha256::digest(onnx)),
        image: manifest::ImageInput {
            input: names::IMAGE.into(),
            size: cfg.image_size,
            resize: cfg.image_size,
            mean: data::IMAGE_MEAN,
            std: data::IMAGE_STD,
        },
        wrench: Some(manifest::WrenchInput {
            input: names::WRENCH.into(),
            mean: norm.wrench_mean,
            std: norm.wrench_std,
        }),
        state: vec![
            manifest::StateTensor {
                input: names::H_IN.into(),
                output: names::H_OUT.into(),
                shape: vec![1, 1, hidden],
            },
            manifest::StateTensor {
                input: names::C_IN.into(),
                output: names::C_OUT.into(),
                shape: vec![1, 1, hidden],
            },
        ],
        action: manifest::ActionOutput {
            output: names::ACTION.into(),
            min: norm.action.min,
            max: norm.action.max,
            gripper_threshold: 0.5,
        },
        self_replay: None,
    }
}

/// The files of a model version every training job registers — the ONNX graph, its manifest,
/// the job's report and config, the loss plot (PNG and SVG) — plus any `extra` of its own.
pub(crate) struct VersionFiles<'a, R: Serialize, C: Serialize> {
    pub onnx: &'a [u8],
    pub manifest: &'a PolicyManifest,
    pub report: &'a R,
    pub config: &'a C,
    pub loss_plot: &'a report::LossPlot,
    pub extra: &'a [(&'a str, &'a [u8])],
}

impl<R: Serialize, C: Serialize> VersionFiles<'_, R, C> {
    /// Registers them as the version `dir` ([`register`]), with the burn weights that
    /// `save_weights` writes into the staging directory.
    pub(crate) fn register(
        &self,
        dir: &Path,
        save_weights: impl FnOnce(&Path) -> Result<(), TrainError>,
    ) -> Result<(), TrainError> {
        let manifest = serde_json::to_string_pretty(self.manifest).expect("manifest");
        let report = serde_json::to_string_pretty(self.report).expect("report");
        let config = serde_json::to_string_pretty(self.config).expect("config");
        let mut files: Vec<(&str, &[u8])> = vec![
            ("policy.onnx", self.onnx),
            ("policy.json", manifest.as_bytes()),
            ("report.json", report.as_bytes()),
            ("config.json", config.as_bytes()),
            ("loss.png", &self.loss_plot.png),
            ("loss.svg", self.loss_plot.svg.as_bytes()),
        ];
        files.extend_from_slice(self.extra);
        register(dir, &files, save_weights)
    }
}

/// The version a job registers (`0` = one past the newest) and its directory, which must not
/// exist yet.
pub(crate) fn version_dir(
    models: &Path,
    name: &str,
    version: u32,
) -> Result<(u32, PathBuf), TrainError> {
    let version = if version == 0 {
        next_version(models, name)
    } else {
        version
    };
    let dir = models.join("policies").join(name).join(version.to_string());
    if dir.exists() {
        return Err(TrainError::BadInput(format!(
            "{} already exists",
            dir.display()
        )));
    }
    Ok((version, dir))
}

/// Registers a model version: its files (and whatever `extra` writes) go into a staging
/// directory beside `dir`, renamed in at the end, so the perception service never sees a
/// half-registered model.
pub(crate) fn register(
    dir: &Path,
    files: &[(&str, &[u8])],
    extra: impl FnOnce(&Path) -> Result<(), TrainError>,
) -> Result<(), TrainError> {
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    let staging = dir.with_file_name(format!(".{name}.staging"));
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging)
        .map_err(|e| TrainError::Io(format!("{}: {e}", staging.display())))?;
    for (file, bytes) in files {
        write_atomic(&staging.join(file), bytes)?;
    }
    extra(&staging)?;
    std::fs::rename(&staging, dir).map_err(|e| TrainError::Io(format!("{}: {e}", dir.display())))
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_compact_cnn_needs_an_image_size_that_pools_into_two_by_two() {
        let with = |architecture, image_size| TrainConfig {
            architecture,
            image_size,
            ..Default::default()
        };
        assert!(with(Architecture::Compact, 64).check().is_ok());
        let e = with(Architecture::Compact, 80).check().unwrap_err();
        assert!(e.to_string().contains("multiple of 32"), "{e}");
        assert!(with(Architecture::MilesResnet18, 80).check().is_ok());
    }
}

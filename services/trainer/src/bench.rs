//! Training throughput on synthetic data: forward + backward + AdamW step on one batch of
//! sequences, the same step `train::run` takes (augmentation excluded, it runs on the CPU
//! beside the step and is measured separately by the `train` progress).

use std::time::Instant;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;

use crate::TrainError;
use crate::nets::{Architecture, BcPolicy, PolicyConfig};
use crate::train::{masked_mse, to_tensors};

pub struct Throughput {
    pub batch: usize,
    pub seq: usize,
    pub frames_per_s: f64,
    pub seconds_per_step: f64,
    pub parameters: usize,
    /// Where a step's time goes (BC policies only).
    pub phases: Option<Phases>,
}

/// Mean wall seconds per step of each part of the step (the CPU backends run eagerly, so each
/// part's kernels have finished when the next starts).
#[derive(Debug, Clone, Copy, Default, serde::Deserialize)]
pub struct Phases {
    /// The host batch into tensors on the device.
    pub upload: f64,
    /// Forward pass and loss, up to reading the loss back.
    pub forward: f64,
    pub backward: f64,
    /// Gradients collected per parameter and the AdamW update.
    pub optimizer: f64,
}

/// Seconds per call of `step` over `steps` calls (at least one), after one warm-up call
/// (allocations, kernel selection).
pub(crate) fn seconds_per_step<M>(
    model: M,
    steps: usize,
    mut step: impl FnMut(M) -> Result<M, TrainError>,
) -> Result<(M, f64), TrainError> {
    let mut model = step(model)?;
    let t0 = Instant::now();
    for _ in 0..steps.max(1) {
        model = step(model)?;
    }
    Ok((model, t0.elapsed().as_secs_f64() / steps.max(1) as f64))
}

pub fn throughput(arch: Architecture, size: u32, steps: usize) -> Result<Throughput, TrainError> {
    let (batch, seq) = (16, 8);
    let size = size as usize;
    let device = Device::default().autodiff();
    device.seed(0);
    let model = BcPolicy::new(&PolicyConfig::new(arch, size), &device);
    let mut optim = crate::adamw::AdamW::default().init();
    let n = batch * seq;
    let b = crate::data::Batch::random(batch, seq, size, 0);
    let mut phases = Phases::default();
    let mut timed = 0usize;
    // The step `optimizer_step` takes in training, its parts timed; the warm-up not counted.
    let step = |model: BcPolicy| {
        // Training samples a fresh batch every step and moves it in; the bench reuses one.
        let batch = b.clone();
        let t0 = Instant::now();
        let (images, wrench, action, mask) = to_tensors(batch, size, &device);
        let t1 = Instant::now();
        let (pred, _) = model.forward(images, wrench, None);
        let loss = masked_mse(pred, action, mask);
        if !loss.clone().into_scalar::<f32>().is_finite() {
            return Err(TrainError::Diverged { epoch: 0, step: 0 });
        }
        let t2 = Instant::now();
        let grads = loss.backward();
        let t3 = Instant::now();
        let grads = GradientsParams::from_grads(grads, &model);
        let model = optim.step(1e-3, model, grads);
        let t4 = Instant::now();
        if timed > 0 {
            phases.upload += (t1 - t0).as_secs_f64();
            phases.forward += (t2 - t1).as_secs_f64();
            phases.backward += (t3 - t2).as_secs_f64();
            phases.optimizer += (t4 - t3).as_secs_f64();
        }
        timed += 1;
        Ok(model)
    };
    let (model, dt) = seconds_per_step(model, steps, step)?;
    let k = steps.max(1) as f64;
    let phases = Phases {
        upload: phases.upload / k,
        forward: phases.forward / k,
        backward: phases.backward / k,
        optimizer: phases.optimizer / k,
    };
    Ok(Throughput {
        batch,
        seq,
        frames_per_s: n as f64 / dt,
        seconds_per_step: dt,
        parameters: model.num_params(),
        phases: Some(phases),
    })
}

/// One network's figures from the PyTorch reference (`benches/reference/torch_bench.py`).
#[derive(Debug, Clone, serde::Deserialize)]
pub struct Reference {
    pub network: String,
    pub frames_per_s: f64,
    pub seconds_per_step: f64,
    pub parameters: usize,
    pub framework: String,
    pub threads: usize,
    /// The BC policies' step by part, as [`Throughput::phases`].
    #[serde(default)]
    pub phases: Option<Phases>,
}

/// The PyTorch reference script, where this source tree keeps it.
pub fn reference_script() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../benches/reference/torch_bench.py")
}

/// Runs the same networks and step in PyTorch (`python` must import torch) with `threads`
/// intra-op threads and parses its JSON lines.
pub fn pytorch_reference(
    python: &std::path::Path,
    networks: &[&str],
    image_size: u32,
    steps: usize,
    threads: usize,
) -> Result<Vec<Reference>, String> {
    let mut cmd = std::process::Command::new(python);
    cmd.arg(reference_script())
        .args(["--image-size", &image_size.to_string()])
        .args(["--steps", &steps.to_string()])
        .args(["--threads", &threads.to_string()]);
    for n in networks {
        cmd.args(["--network", n]);
    }
    if crate::heap::enabled() {
        // Like for like: the peer's glibc keeps its heap between steps as this process's does.
        let tunables = match std::env::var("GLIBC_TUNABLES") {
            Ok(t) if !t.is_empty() => format!("{t}:{}", crate::heap::glibc_tunables()),
            _ => crate::heap::glibc_tunables(),
        };
        cmd.env("GLIBC_TUNABLES", tunables);
    }
    let out = cmd.output().map_err(|e| {
        format!(
            "cannot run {}: {e} (bash scripts/torch-env.sh installs PyTorch and prints its python)",
            python.display()
        )
    })?;
    if !out.status.success() {
        return Err(format!(
            "{} {} failed ({}): {}",
            python.display(),
            reference_script().display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).map_err(|e| format!("bad reference line {l:?}: {e}")))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_phases_are_the_step() {
        let r = throughput(Architecture::Compact, 32, 2).unwrap();
        let p = r.phases.expect("a BC policy's step by part");
        let parts = [p.upload, p.forward, p.backward, p.optimizer];
        assert!(parts.iter().all(|&s| s > 0.0), "{p:?}");
        // The parts are the step but for the loop and the timer reads.
        let sum: f64 = parts.iter().sum();
        assert!(
            sum <= r.seconds_per_step && sum >= 0.9 * r.seconds_per_step,
            "{p:?} against {} s/step",
            r.seconds_per_step
        );
    }
}

//! Training throughput on synthetic data: forward + backward + AdamW step on one batch of
//! sequences, the same step `train::run` takes (augmentation excluded, it runs on the CPU
//! beside the step and is measured separately by the `train` progress).

use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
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
}

pub fn throughput(arch: Architecture, size: u32, steps: usize) -> Result<Throughput, TrainError> {
    let (batch, seq) = (16, 8);
    let size = size as usize;
    let device = Device::default().autodiff();
    device.seed(0);
    let mut model = BcPolicy::new(&PolicyConfig::new(arch, size), &device);
    let mut optim = AdamWConfig::new().init();
    let n = batch * seq;
    let b = crate::data::Batch::random(batch, seq, size, 0);
    let mut step = |model: BcPolicy| {
        let (images, wrench, action, mask) = to_tensors(&b, size, &device);
        let (pred, _) = model.forward(images, wrench, None);
        let loss = masked_mse(pred, action, mask);
        let _ = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        optim.step(1e-3, model, grads)
    };
    // One warm-up step (allocations, kernel selection).
    model = step(model);
    let t0 = Instant::now();
    for _ in 0..steps.max(1) {
        model = step(model);
    }
    let dt = t0.elapsed().as_secs_f64() / steps.max(1) as f64;
    Ok(Throughput {
        batch,
        seq,
        frames_per_s: n as f64 / dt,
        seconds_per_step: dt,
        parameters: model.num_params(),
    })
}

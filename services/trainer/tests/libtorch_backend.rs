//! burn's LibTorch backend (`--features tch`, the patched copy in vendor/burn-tch) against burn
//! flex on the same weights and batch: the same loss and the same gradient for every parameter.
//! The patch replaces ReLU's backward and batch norm with LibTorch's own kernels; this is what
//! holds them to burn's definitions.
//!
//! ```sh
//! eval "$(bash scripts/libtorch-env.sh)"
//! cargo test --workspace --locked --features miles-trainer/tch --test libtorch_backend
//! ```
#![cfg(feature = "tch")]
// burn-tch, and so `Device::libtorch`, is deprecated upstream: vendor/README.md.
#![allow(deprecated)]

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::BatchNorm;
use burn::optim::GradientsParams;
use burn::prelude::*;
use miles_trainer::data::Batch;
use miles_trainer::nets::{Architecture, BcPolicy, PolicyConfig};
use miles_trainer::train::{masked_mse, to_tensors};

/// Every float parameter's gradient, in the module's order, as host vectors (`None` for batch
/// norm's running statistics, which have none).
struct Collect<'a> {
    grads: &'a GradientsParams,
    out: Vec<(String, Option<Vec<f32>>)>,
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32")
}

impl ModuleVisitor for Collect<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let grad = self.grads.get::<D>(param.id).map(host);
        self.out
            .push((format!("{} {:?}", param.id, param.shape()), grad));
    }
}

/// The largest difference between `a` and `b` relative to `a`'s largest entry (sums over the
/// batch run in a different order on the two backends).
fn relative_difference(a: &[f32], b: &[f32]) -> f32 {
    let scale = a.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / scale)
        .fold(0f32, f32::max)
}

/// Every batch norm's running mean and variance, as the forward pass left them.
fn running_statistics(model: &BcPolicy) -> Vec<Vec<f32>> {
    let mut norms: Vec<&BatchNorm> = Vec::new();
    if let Some(c) = &model.compact {
        norms.extend(c.layers.iter().map(|l| &l.bn));
    }
    if let Some(r) = &model.resnet {
        norms.push(&r.stem.bn);
        for b in &r.blocks {
            norms.extend([&b.a.bn, &b.b.bn]);
            norms.extend(b.down.as_ref().map(|d| &d.bn));
        }
    }
    norms
        .iter()
        .flat_map(|bn| [bn.running_mean.value_sync(), bn.running_var.value_sync()])
        .map(host)
        .collect()
}

/// What one training step computed, on the host.
struct Step {
    loss: f32,
    /// Per parameter (named by id and shape): its gradient, `None` for running statistics.
    grads: Vec<(String, Option<Vec<f32>>)>,
    /// Every batch norm's running mean and variance after the forward pass.
    statistics: Vec<Vec<f32>>,
}

/// One training step's loss, gradients and running statistics on `device`.
fn one_step(model: BcPolicy, batch: &Batch, size: usize, device: &Device) -> Step {
    let model = model.fork(device);
    let (images, wrench, action, mask) = to_tensors(batch, size, device);
    let (pred, _) = model.forward(images, wrench, None);
    let loss = masked_mse(pred, action, mask);
    let value = loss.clone().into_scalar::<f32>();
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    let mut visitor = Collect {
        grads: &grads,
        out: Vec::new(),
    };
    model.visit(&mut visitor);
    Step {
        loss: value,
        grads: visitor.out,
        statistics: running_statistics(&model),
    }
}

fn backends_agree(arch: Architecture, size: usize) {
    let flex = Device::flex().autodiff();
    flex.seed(3);
    let cfg = PolicyConfig::new(arch, size);
    let record = BcPolicy::new(&cfg, &flex).into_record();
    // The same weights twice, each with running statistics of its own (a clone shares them).
    let initial = || BcPolicy::new(&cfg, &flex).load_record(record.clone());
    let batch = Batch::random(3, 4, size, 11);
    let a = one_step(initial(), &batch, size, &flex);
    let b = one_step(initial(), &batch, size, &Device::libtorch().autodiff());
    let (loss_flex, loss_tch) = (a.loss, b.loss);

    assert!(
        (loss_flex - loss_tch).abs() <= 1e-4 * loss_flex.abs().max(1.0),
        "loss: flex {loss_flex}, LibTorch {loss_tch}"
    );
    assert_eq!(a.grads.len(), b.grads.len());
    let mut gradients = 0;
    for ((name, ga), (_, gb)) in a.grads.iter().zip(&b.grads) {
        let (ga, gb) = match (ga, gb) {
            (Some(ga), Some(gb)) => (ga, gb),
            (None, None) => continue,
            _ => panic!("{name}: a gradient on one backend only"),
        };
        gradients += 1;
        let worst = relative_difference(ga, gb);
        assert!(
            worst <= 2e-3,
            "{}: gradient {name} differs by {worst} of its largest entry",
            arch.name()
        );
    }
    let norms = match arch {
        Architecture::Compact => 3,
        Architecture::MilesResnet18 => 20,
    };
    // Every weight, bias, batch-norm scale and shift.
    assert!(gradients >= 3 * norms + 8, "{gradients} gradients compared");
    assert_eq!(a.statistics.len(), 2 * norms);
    for (i, (sa, sb)) in a.statistics.iter().zip(&b.statistics).enumerate() {
        let worst = relative_difference(sa, sb);
        assert!(
            worst <= 1e-4,
            "{}: batch norm {}'s running {} differs by {worst}",
            arch.name(),
            i / 2,
            ["mean", "variance"][i % 2]
        );
    }
}

#[test]
fn compact_gradients_agree_with_flex() {
    backends_agree(Architecture::Compact, 64);
}

#[test]
fn resnet18_gradients_agree_with_flex() {
    backends_agree(Architecture::MilesResnet18, 32);
}

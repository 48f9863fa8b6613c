//! One training step on burn flex and on another backend (LibTorch, a GPU), from the same
//! weights and batch: the same loss, every gradient and every batch-norm running statistic.
//! Shared by `libtorch_backend.rs` and `gpu_backend.rs`; each uses part of it.
#![allow(dead_code)]

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::BatchNorm;
use burn::optim::GradientsParams;
use burn::prelude::*;
use miles_trainer::data::Batch;
use miles_trainer::nets::{Architecture, BcPolicy, Dsae, DsaeConfig, PolicyConfig};
use miles_trainer::train::{masked_mse, to_tensors};

/// Every float parameter's gradient, in the module's order, as host vectors (`None` for batch
/// norm's running statistics, which have none).
pub struct Collect<'a> {
    pub grads: &'a GradientsParams,
    pub out: Vec<(String, Option<Vec<f32>>)>,
}

pub fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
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
pub fn relative_difference(a: &[f32], b: &[f32]) -> f32 {
    let scale = a.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / scale)
        .fold(0f32, f32::max)
}

/// The policy's batch norms, in order.
pub fn policy_norms(model: &BcPolicy) -> Vec<&BatchNorm> {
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
}

pub fn dsae_norms(model: &Dsae) -> Vec<&BatchNorm> {
    vec![&model.c1.bn, &model.c2.bn]
}

/// What one training step computed, on the host.
pub struct Step {
    pub loss: f32,
    /// Per parameter (named by id and shape): its gradient, `None` for running statistics.
    pub grads: Vec<(String, Option<Vec<f32>>)>,
    /// Every batch norm's running mean and variance after the forward pass.
    pub statistics: Vec<Vec<f32>>,
}

/// One training step of `model` on `device`: the loss, every gradient and the running
/// statistics of the batch norms `norms` names.
pub fn one_step<M: Module>(
    model: M,
    device: &Device,
    loss: impl Fn(&M, &Device) -> Tensor<1>,
    norms: impl Fn(&M) -> Vec<&BatchNorm>,
) -> Step {
    let model = model.fork(device);
    let l = loss(&model, device);
    let value = l.clone().into_scalar::<f32>();
    let grads = GradientsParams::from_grads(l.backward(), &model);
    let mut visitor = Collect {
        grads: &grads,
        out: Vec::new(),
    };
    model.visit(&mut visitor);
    let statistics = norms(&model)
        .iter()
        .flat_map(|bn| [bn.running_mean.value_sync(), bn.running_var.value_sync()])
        .map(host)
        .collect();
    Step {
        loss: value,
        grads: visitor.out,
        statistics,
    }
}

/// The two backends' steps agree: loss, every gradient, every running statistic (`b` is the
/// backend under test, named `other` in the messages).
pub fn assert_agree(what: &str, other: &str, a: &Step, b: &Step, norms: usize, parameters: usize) {
    assert!(
        (a.loss - b.loss).abs() <= 1e-4 * a.loss.abs().max(1.0),
        "{what}: loss: flex {}, {other} {}",
        a.loss,
        b.loss
    );
    assert_eq!(a.grads.len(), b.grads.len());
    let mut gradients = 0;
    for ((name, ga), (_, gb)) in a.grads.iter().zip(&b.grads) {
        let (ga, gb) = match (ga, gb) {
            (Some(ga), Some(gb)) => (ga, gb),
            (None, None) => continue,
            _ => panic!("{what}: {name}: a gradient on one backend only"),
        };
        gradients += 1;
        let worst = relative_difference(ga, gb);
        assert!(
            worst <= 2e-3,
            "{what}: gradient {name} differs by {worst} of its largest entry"
        );
    }
    assert!(
        gradients >= parameters,
        "{what}: {gradients} gradients compared"
    );
    assert_eq!(a.statistics.len(), 2 * norms);
    for (i, (sa, sb)) in a.statistics.iter().zip(&b.statistics).enumerate() {
        let worst = relative_difference(sa, sb);
        assert!(
            worst <= 1e-4,
            "{what}: batch norm {}'s running {} differs by {worst}",
            i / 2,
            ["mean", "variance"][i % 2]
        );
    }
}

/// One training step of the BC policy `arch` at `size`², from the same weights and batch, on
/// flex and on `device` (named `other`): they agree.
pub fn policy_backends_agree(arch: Architecture, size: usize, other: &str, device: &Device) {
    let flex = Device::flex().autodiff();
    flex.seed(3);
    let cfg = PolicyConfig::new(arch, size);
    let record = BcPolicy::new(&cfg, &flex).into_record();
    // The same weights twice, each with running statistics of its own (a clone shares them).
    let initial = || BcPolicy::new(&cfg, &flex).load_record(record.clone());
    let batch = Batch::random(3, 4, size, 11);
    let loss = |model: &BcPolicy, device: &Device| {
        let (images, wrench, action, mask) = to_tensors(batch.clone(), size, device);
        let (pred, _) = model.forward(images, wrench, None);
        masked_mse(pred, action, mask)
    };
    let a = one_step(initial(), &flex, loss, policy_norms);
    let b = one_step(initial(), device, loss, policy_norms);
    let norms = policy_norms(&initial()).len();
    assert_eq!(
        norms,
        match arch {
            Architecture::Compact => 3,
            Architecture::MilesResnet18 => 20,
        }
    );
    // Every weight, bias, batch-norm scale and shift.
    assert_agree(arch.name(), other, &a, &b, norms, 3 * norms + 8);
}

/// One training step of Self-Replay's keypoint network (a convolution with a bias, the spatial
/// softmax, the heads) on flex and on `device` (named `other`): they agree.
pub fn keypoint_backends_agree(other: &str, device: &Device) {
    let flex = Device::flex().autodiff();
    flex.seed(5);
    let cfg = DsaeConfig::default();
    let record = Dsae::new(&cfg, &flex).into_record();
    let initial = || Dsae::new(&cfg, &flex).load_record(record.clone());
    let (b, size) = (4, cfg.image_size);
    let pixels: Vec<f32> = (0..b * 3 * size * size)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
        .collect();
    // Every output in the loss, so every head's gradient is compared.
    let loss = |model: &Dsae, device: &Device| {
        let x = Tensor::<4>::from_data(TensorData::new(pixels.clone(), [b, 3, size, size]), device);
        let o = model.forward(x);
        [
            o.keypoints,
            o.reconstruction,
            o.action,
            o.stage_logits,
            o.reached_logit,
        ]
        .into_iter()
        .map(|t| t.square().mean())
        .reduce(|x, y| x + y)
        .expect("outputs")
    };
    let a = one_step(initial(), &flex, loss, dsae_norms);
    let bt = one_step(initial(), device, loss, dsae_norms);
    assert_agree("self-replay-dsae", other, &a, &bt, 2, 12);
}

//! burn's LibTorch backend (`--features tch`, the patched copy in vendor/burn-tch) against burn
//! flex on the same weights and batch: the same loss and the same gradient for every parameter.
//! The patch replaces ReLU's backward and batch norm with LibTorch's own kernels; this is what
//! holds them to burn's definitions.
//!
//! ```sh
//! eval "$(bash scripts/libtorch-env.sh)"
//! cargo test -p miles-trainer --locked --features tch --test libtorch_backend
//! ```
#![cfg(feature = "tch")]
// burn-tch, and so `Device::libtorch`, is deprecated upstream: vendor/README.md.
#![allow(deprecated)]

mod common;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use common::{Collect, host, keypoint_backends_agree, policy_backends_agree, relative_difference};
use miles_trainer::nets::{Architecture, BcPolicy, PolicyConfig};

#[test]
fn compact_gradients_agree_with_flex() {
    policy_backends_agree(
        Architecture::Compact,
        64,
        "LibTorch",
        &Device::libtorch().autodiff(),
    );
}

#[test]
fn resnet18_gradients_agree_with_flex() {
    policy_backends_agree(
        Architecture::MilesResnet18,
        32,
        "LibTorch",
        &Device::libtorch().autodiff(),
    );
}

#[test]
fn keypoint_network_gradients_agree_with_flex() {
    keypoint_backends_agree("LibTorch", &Device::libtorch().autodiff());
}

/// The policy's LSTM alone, from the zero state, on LibTorch through ATen's `lstm` and on flex
/// through burn's cell: the same hidden states, final state and gradients (of the input and of
/// every weight and bias) for a loss that reads all three outputs, and the LibTorch side took
/// ATen's path (the counter is the thread's); and without autodiff, the same outputs through
/// ATen's forward alone.
#[test]
fn aten_lstm_is_burns_cell() {
    use miles_trainer::libtorch_lstm::sequences;
    let flex = Device::flex().autodiff();
    flex.seed(9);
    let cfg = PolicyConfig::new(Architecture::Compact, 32);
    let record = BcPolicy::new(&cfg, &flex).into_record();
    let (b, t, f) = (3, 5, cfg.image_features + cfg.wrench_features);
    let xs: Vec<f32> = (0..b * t * f)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
        .collect();
    let run = |device: &Device| {
        let lstm = BcPolicy::new(&cfg, &flex)
            .load_record(record.clone())
            .lstm
            .fork(device);
        let x =
            Tensor::<3>::from_data(TensorData::new(xs.clone(), [b, t, f]), device).require_grad();
        let (hs, (h, c)) = lstm.forward(x.clone(), None);
        let outputs = [host(hs.clone()), host(h.clone()), host(c.clone())];
        let loss = hs.square().mean() + (h * 0.5).sum() + c.powf_scalar(3.0).mean();
        let grads = loss.backward();
        let gx = host(x.grad(&grads).expect("x's gradient"));
        let params = GradientsParams::from_grads(grads, &lstm);
        let mut visitor = Collect {
            grads: &params,
            out: Vec::new(),
        };
        lstm.visit(&mut visitor);
        (outputs, gx, visitor.out)
    };
    let before = sequences();
    let (out_a, gx_a, grads_a) = run(&flex);
    assert_eq!(sequences(), before, "flex took ATen's LSTM");
    let (out_b, gx_b, grads_b) = run(&Device::libtorch().autodiff());
    assert_eq!(sequences(), before + 1, "LibTorch ran burn's cell");
    for (what, (a, b)) in ["hidden states", "h", "c"]
        .iter()
        .zip(out_a.iter().zip(&out_b))
    {
        let worst = relative_difference(a, b);
        assert!(worst <= 1e-5, "{what} differ by {worst}");
    }
    let worst = relative_difference(&gx_a, &gx_b);
    assert!(worst <= 1e-4, "the input's gradient differs by {worst}");
    assert_eq!(grads_a.len(), 4, "two weights, two biases");
    for ((name, a), (_, b)) in grads_a.iter().zip(&grads_b) {
        let (a, b) = (
            a.as_ref().expect("flex gradient"),
            b.as_ref().expect("LibTorch gradient"),
        );
        let worst = relative_difference(a, b);
        assert!(worst <= 1e-4, "gradient {name} differs by {worst}");
    }
    // Without autodiff (validation): ATen's forward alone, the same outputs.
    let plain = Device::libtorch();
    let lstm = BcPolicy::new(&cfg, &flex)
        .load_record(record.clone())
        .lstm
        .valid()
        .fork(&plain);
    let x = Tensor::<3>::from_data(TensorData::new(xs.clone(), [b, t, f]), &plain);
    let (hs, (h, c)) = lstm.forward(x, None);
    assert_eq!(sequences(), before + 2, "plain LibTorch ran burn's cell");
    for (what, (a, b)) in
        ["hidden states", "h", "c"]
            .iter()
            .zip(out_a.iter().zip(&[host(hs), host(h), host(c)]))
    {
        let worst = relative_difference(a, b);
        assert!(worst <= 1e-5, "without autodiff, {what} differ by {worst}");
    }
}

/// A linear layer trained 20 steps with the trainer's AdamW, on burn flex (the tensor-op step)
/// and on LibTorch (ATen's fused kernel, in place): the same parameters after, and every
/// update on LibTorch went through the fused kernel; and on LibTorch with a clone of the
/// layer held over each step (the kernel must not write into shared storage): the tensor-op
/// step, the same parameters again. (One test: the fused-update counter is process-wide.)
#[test]
fn fused_adamw_on_libtorch_is_the_tensor_op_step() {
    use burn::nn::{Linear, LinearConfig};
    use miles_trainer::adamw::{AdamW, fused_steps};

    let flex = Device::flex().autodiff();
    flex.seed(9);
    let record = LinearConfig::new(6, 4).init(&flex).into_record();
    let x: Vec<f32> = (0..8 * 6)
        .map(|i| ((i * 37 % 17) as f32 - 8.0) / 5.0)
        .collect();
    let train = |device: &Device, hold_a_clone: bool| {
        let mut model: Linear = LinearConfig::new(6, 4)
            .init(&flex)
            .load_record(record.clone())
            .fork(device);
        let mut optim = AdamW::new(0.05).init();
        let x = Tensor::<2>::from_data(TensorData::new(x.clone(), [8, 6]), device);
        for i in 0..20 {
            let loss = model
                .forward(x.clone().mul_scalar(1.0 + i as f32 * 0.05))
                .sub_scalar(0.3)
                .square()
                .mean();
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            let held = hold_a_clone.then(|| model.clone());
            model = optim.step(1e-2, model, grads);
            drop(held);
        }
        [host(model.weight.val()), host(model.bias.unwrap().val())]
    };
    let before = fused_steps();
    let a = train(&flex, false);
    assert_eq!(fused_steps(), before, "flex took the fused kernel");
    let b = train(&Device::libtorch().autodiff(), false);
    assert_eq!(
        fused_steps() - before,
        2 * 20,
        "weight and bias, 20 steps each"
    );
    let fused = fused_steps();
    let c = train(&Device::libtorch().autodiff(), true);
    assert_eq!(
        fused_steps(),
        fused,
        "the kernel wrote into shared parameters"
    );
    let start = host(
        LinearConfig::new(6, 4)
            .init(&flex)
            .load_record(record.clone())
            .weight
            .val(),
    );
    for other in [&b, &c] {
        for (name, (pa, pb)) in ["weight", "bias"].iter().zip(a.iter().zip(other)) {
            for (x, y) in pa.iter().zip(pb) {
                assert!(
                    (x - y).abs() <= 1e-5 * x.abs().max(1.0),
                    "{name}: flex {x}, LibTorch {y}"
                );
            }
        }
    }
    // The 20 steps moved the weights (the comparison is not between two untouched copies).
    assert!(a[0].iter().zip(&start).any(|(x, s)| (x - s).abs() > 0.05));
}

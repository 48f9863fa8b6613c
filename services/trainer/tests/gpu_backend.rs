//! burn's GPU backend (`--features wgpu`: burn's cubecl kernels on the machine's wgpu adapter)
//! against burn flex on the same weights and batch: the same loss, the same gradient for every
//! parameter and the same batch-norm statistics, for both BC networks and the keypoint network.
//! `scripts/gpu-bench.sh` runs it first on a machine with a GPU; without one, Mesa's software
//! Vulkan driver (llvmpipe, Debian's `mesa-vulkan-drivers`) runs the same kernels on the CPU.
//!
//! ```sh
//! cargo test -p miles-trainer --locked --features wgpu --test gpu_backend
//! ```
#![cfg(feature = "wgpu")]

mod common;

use burn::module::Module;
use burn::prelude::*;
use burn::tensor::DeviceKind;
use common::{host, keypoint_backends_agree, policy_backends_agree, relative_difference};
use miles_trainer::nets::Architecture;

/// The adapter wgpu picks (a discrete GPU first; llvmpipe where it is the only one).
fn gpu() -> Device {
    Device::wgpu(DeviceKind::DefaultDevice).autodiff()
}

/// Each named output of one op on flex and on the GPU agrees within 1e-5 of its largest entry.
fn assert_outputs_agree(op: &str, flex: &[(&str, Vec<f32>)], gpu: &[(&str, Vec<f32>)]) {
    for ((what, a), (_, b)) in flex.iter().zip(gpu) {
        let worst = relative_difference(a, b);
        assert!(worst <= 1e-5, "{op}: {what} differs by {worst}");
    }
}

#[test]
fn compact_gradients_agree_with_flex() {
    policy_backends_agree(Architecture::Compact, 64, "wgpu", &gpu());
}

#[test]
fn resnet18_gradients_agree_with_flex() {
    policy_backends_agree(Architecture::MilesResnet18, 32, "wgpu", &gpu());
}

#[test]
fn keypoint_network_gradients_agree_with_flex() {
    keypoint_backends_agree("wgpu", &gpu());
}

/// ResNet-18's convolutions at 32² (the shapes of its stages), one at a time: the output, the
/// input's and the weight's gradients agree with flex to float rounding.
#[test]
fn resnet18_convolutions_agree_with_flex() {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    for (cin, cout, k, s, p, hw, n) in [
        (128, 256, 3, 2, 1, 4, 12),
        (256, 256, 3, 1, 1, 2, 12),
        (128, 256, 1, 2, 0, 4, 12),
        (64, 64, 3, 1, 1, 8, 12),
        (256, 512, 3, 2, 1, 2, 12),
        (512, 512, 3, 1, 1, 1, 12),
        (256, 512, 1, 2, 0, 2, 12),
        (64, 128, 1, 2, 0, 8, 12),
        (3, 64, 7, 2, 3, 32, 12),
    ] {
        let flex = Device::flex().autodiff();
        flex.seed(1);
        let cfg = Conv2dConfig::new([cin, cout], [k, k])
            .with_stride([s, s])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .with_bias(false);
        let record = cfg.init(&flex).into_record();
        let xs: Vec<f32> = (0..n * cin * hw * hw)
            .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
            .collect();
        let run = |d: &Device| {
            let conv = cfg.init(&flex).load_record(record.clone()).fork(d);
            let x = Tensor::<4>::from_data(TensorData::new(xs.clone(), [n, cin, hw, hw]), d)
                .require_grad();
            let y = conv.forward(x.clone());
            let w = y.clone().detach().sin();
            let loss = (y.clone() * w).sum();
            let g = loss.backward();
            [
                ("output", host(y)),
                ("dx", host(x.grad(&g).unwrap())),
                ("dw", host(conv.weight.grad(&g).unwrap())),
            ]
        };
        let op = format!("{cin}->{cout} k{k} s{s} at {hw}²");
        assert_outputs_agree(&op, &run(&flex), &run(&gpu()));
    }
}

/// Batch norm then ReLU at ResNet-18's smallest maps (2² and 1² at 32², 12 frames), on inputs
/// offset from zero: the output and the gradients agree with flex to float rounding.
#[test]
fn small_batch_norms_agree_with_flex() {
    use burn::nn::BatchNormConfig;
    for (c, hw, n, offset) in [
        (256, 2, 12, 0.0f32),
        (256, 2, 12, 3.0),
        (64, 8, 12, 3.0),
        (512, 1, 12, 3.0),
    ] {
        let flex = Device::flex().autodiff();
        let cfg = BatchNormConfig::new(c);
        let record = cfg.init(&flex).into_record();
        let xs: Vec<f32> = (0..n * c * hw * hw)
            .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0 + offset)
            .collect();
        let run = |d: &Device| {
            let bn = cfg.init(&flex).load_record(record.clone()).fork(d);
            let x = Tensor::<4>::from_data(TensorData::new(xs.clone(), [n, c, hw, hw]), d)
                .require_grad();
            let y = burn::tensor::activation::relu(bn.forward(x.clone()));
            let w = x.clone().detach().cos();
            let loss = (y.clone() * w).sum();
            let g = loss.backward();
            [
                ("output", host(y)),
                ("dx", host(x.grad(&g).unwrap())),
                ("dgamma", host(bn.gamma.grad(&g).unwrap())),
                ("dbeta", host(bn.beta.grad(&g).unwrap())),
            ]
        };
        let op = format!("batch norm {c} at {hw}² + {offset}");
        assert_outputs_agree(&op, &run(&flex), &run(&gpu()));
    }
}

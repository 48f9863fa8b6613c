//! AdamW (Loshchilov & Hutter, decoupled weight decay) with burn's defaults and burn's state,
//! its update written in fewer tensor operations: burn's `AdamW` takes ~15 a parameter (each
//! bias correction and the learning rate a pass of its own), this one 13, the corrections and
//! the learning rate folded into two scalars,
//!
//! `p ← p·(1 − lr·λ) − m · (lr·√c₂ / c₁) / (√v + ε·√c₂)`, with `c = 1 − βᵗ`,
//!
//! which is burn's `p·(1 − lr·λ) − lr · (m / c₁) / (√(v / c₂) + ε)` multiplied through by `√c₂`.
//! The state is burn's [`AdamWState`], so a checkpoint's optimizer record reads either way.

use burn::optim::{AdamWState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer};
use burn::prelude::*;

#[derive(Debug, Clone)]
pub struct AdamW {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    weight_decay: f32,
}

impl AdamW {
    /// burn's `AdamWConfig::new()` defaults (β = 0.9, 0.999; ε = 1e-5) with `weight_decay`.
    pub fn new(weight_decay: f32) -> Self {
        Self {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-5,
            weight_decay,
        }
    }

    /// The optimizer over a whole module.
    pub fn init(self) -> ModuleOptimizer {
        ModuleOptimizer::from(self)
    }
}

impl Default for AdamW {
    /// burn's `AdamWConfig::new()`, weight decay 1e-4 included.
    fn default() -> Self {
        Self::new(1e-4)
    }
}

impl Optimizer for AdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        #[cfg(feature = "tch")]
        let (tensor, grad, state) = match libtorch::step(self, lr, tensor, grad, state) {
            Ok(done) => return done,
            Err(inputs) => inputs,
        };
        let momentum = update_moments(self, grad, state.map(|s| s.momentum));
        let tensor = update_parameter(self, lr, tensor, &momentum);
        (tensor, Some(AdamWState::new(momentum)))
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}

/// `m ← β₁·m + (1 − β₁)·g`, `v ← β₂·v + (1 − β₂)·g²` (from zero on the first step).
fn update_moments<const D: usize>(
    a: &AdamW,
    grad: Tensor<D>,
    state: Option<AdaptiveMomentumState<D>>,
) -> AdaptiveMomentumState<D> {
    let g1 = grad.clone().mul_scalar(1.0 - a.beta_1);
    let g2 = grad.square().mul_scalar(1.0 - a.beta_2);
    match state {
        Some(s) => AdaptiveMomentumState::new(
            s.time + 1,
            s.moment_1.mul_scalar(a.beta_1).add(g1),
            s.moment_2.mul_scalar(a.beta_2).add(g2),
        ),
        None => AdaptiveMomentumState::new(1, g1, g2),
    }
}

/// The decoupled decay and the bias-corrected step, the corrections folded into two scalars.
fn update_parameter<const D: usize>(
    a: &AdamW,
    lr: LearningRate,
    tensor: Tensor<D>,
    m: &AdaptiveMomentumState<D>,
) -> Tensor<D> {
    let time = m.time as i32;
    // The corrections in f32, as burn computes them.
    let c1 = 1f32 - a.beta_1.powi(time);
    let sqrt_c2 = (1f32 - a.beta_2.powi(time)).sqrt();
    let step = m
        .moment_1
        .clone()
        .mul_scalar(lr as f32 * sqrt_c2 / c1)
        .div(m.moment_2.clone().sqrt().add_scalar(a.epsilon * sqrt_c2));
    let decay = lr * a.weight_decay as f64;
    if decay == 0.0 {
        tensor - step
    } else {
        tensor.mul_scalar(1.0 - decay) - step
    }
}

/// On LibTorch (`--features tch`), the whole step as one ATen kernel, PyTorch's
/// `AdamW(fused=True)`: one pass over the parameter, its gradient and its moments, in place.
#[cfg(feature = "tch")]
#[allow(deprecated)] // burn marks its LibTorch backend deprecated; vendor/ carries a patched copy
mod libtorch {
    use super::AdamW;
    use burn::optim::{AdamWState, AdaptiveMomentumState, LearningRate};
    use burn::prelude::*;
    use burn_tch::{AdamWStep, LibTorch, fused_adamw};
    use std::sync::atomic::{AtomicUsize, Ordering};

    pub(super) static FUSED_STEPS: AtomicUsize = AtomicUsize::new(0);

    type Inputs<const D: usize> = (Tensor<D>, Tensor<D>, Option<AdamWState<D>>);
    type Stepped<const D: usize> = (Tensor<D>, Option<AdamWState<D>>);

    /// The fused step where the parameter lives on LibTorch's CPU device and the kernel takes
    /// it; the inputs back otherwise (the tensor-op step then runs). (The inputs are moved
    /// back, not boxed: once per parameter and step.)
    #[allow(clippy::result_large_err)]
    pub(super) fn step<const D: usize>(
        a: &AdamW,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<AdamWState<D>>,
    ) -> Result<Stepped<D>, Inputs<D>> {
        if tensor.device().inner() != Device::libtorch() {
            return Err((tensor, grad, state));
        }
        let prim = |t: Tensor<D>| t.try_into_primitive::<LibTorch>().expect("on LibTorch");
        let wrap = |t| Tensor::<D>::from_primitive::<LibTorch>(t);
        let fresh = state.is_none();
        let (time, m, v) = match state {
            Some(s) => (s.momentum.time, s.momentum.moment_1, s.momentum.moment_2),
            None => (0, tensor.zeros_like(), tensor.zeros_like()),
        };
        let h = AdamWStep {
            step: time + 1,
            lr,
            beta1: a.beta_1 as f64,
            beta2: a.beta_2 as f64,
            weight_decay: a.weight_decay as f64,
            eps: a.epsilon as f64,
        };
        let g = prim(grad);
        let moments =
            |time, m, v| AdamWState::new(AdaptiveMomentumState::new(time, wrap(m), wrap(v)));
        match fused_adamw(prim(tensor), &g, prim(m), prim(v), h) {
            Ok([p, m, v]) => {
                FUSED_STEPS.fetch_add(1, Ordering::Relaxed);
                Ok((wrap(p), Some(moments(time + 1, m, v))))
            }
            Err([p, m, v]) => Err((wrap(p), wrap(g), (!fresh).then(|| moments(time, m, v)))),
        }
    }
}

/// How many parameter updates took LibTorch's fused kernel in this process (0 without
/// `--features tch`): what the LibTorch backend test checks the path by.
pub fn fused_steps() -> usize {
    #[cfg(feature = "tch")]
    {
        libtorch::FUSED_STEPS.load(std::sync::atomic::Ordering::Relaxed)
    }
    #[cfg(not(feature = "tch"))]
    {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::optim::{AdamWConfig, GradientsParams};

    /// `steps` steps of `optim` on one linear layer from fixed weights and inputs (no random
    /// draws: tests share burn's generator across threads).
    fn train(mut optim: ModuleOptimizer, steps: usize) -> Vec<f32> {
        let device = Device::default().autodiff();
        let fixed = |n: usize, k: usize| -> Vec<f32> {
            (0..n)
                .map(|i| ((i * k % 23) as f32 - 11.0) / 10.0)
                .collect()
        };
        let mut model: Linear = LinearConfig::new(5, 3).init(&device);
        model.weight = model.weight.map(|_| {
            Tensor::from_data(TensorData::new(fixed(15, 7), [5, 3]), &device).require_grad()
        });
        model.bias = model.bias.map(|b| {
            b.map(|_| Tensor::from_data(TensorData::new(fixed(3, 5), [3]), &device).require_grad())
        });
        let x = Tensor::<2>::from_data(TensorData::new(fixed(40, 13), [8, 5]), &device);
        for i in 0..steps {
            let y = model.forward(x.clone().mul_scalar(1.0 + i as f32 * 0.1));
            let loss = y.square().mean();
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(1e-2, model, grads);
        }
        let w: Vec<f32> = model.weight.val().into_data().try_to_vec::<f32>().unwrap();
        let b: Vec<f32> = model
            .bias
            .unwrap()
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        w.into_iter().chain(b).collect()
    }

    /// The folded update is burn's AdamW to float rounding, weight decay and bias
    /// correction included, over enough steps for both to matter.
    #[test]
    fn the_folded_update_is_burns_adamw() {
        for wd in [0.0, 0.5] {
            let ours = train(AdamW::new(wd).init(), 30);
            let burns = train(AdamWConfig::new().with_weight_decay(wd).init(), 30);
            for (a, b) in ours.iter().zip(&burns) {
                assert!(
                    (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                    "{a} vs {b} (wd {wd})"
                );
            }
            // And it moved the parameters away from where they started.
            let start = train(AdamW::new(wd).init(), 0);
            assert!(ours.iter().zip(&start).any(|(a, b)| (a - b).abs() > 1e-2));
        }
    }
}

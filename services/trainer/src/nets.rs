//! The networks, in burn: the MILES behavioural-cloning policy (an image encoder — ResNet-18 as
//! in the paper, or a compact CNN for CPUs — plus a force-torque MLP into an LSTM and action
//! heads) and Self-Replay's deep spatial autoencoder with its heads.
//!
//! Every module here has a twin in the `export` module that writes the same computation as ONNX
//! nodes; the export test holds the two to 1e-4.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{AvgPool2dConfig, MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::{relu, sigmoid, softmax, tanh};
use serde::{Deserialize, Serialize};

/// Which image encoder the policy uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    /// The paper's: ResNet-18 (1000-d output), force MLP (100-d), LSTM 1000.
    MilesResnet18,
    /// The same interface with a three-layer CNN, sized for CPU training in minutes.
    Compact,
}

impl Architecture {
    pub fn name(self) -> &'static str {
        match self {
            Self::MilesResnet18 => "miles-resnet18",
            Self::Compact => "compact",
        }
    }
}

/// Sizes of the BC policy.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PolicyConfig {
    pub architecture: Architecture,
    pub image_size: usize,
    pub image_features: usize,
    pub wrench_features: usize,
    pub hidden: usize,
}

impl PolicyConfig {
    pub fn new(architecture: Architecture, image_size: usize) -> Self {
        match architecture {
            Architecture::MilesResnet18 => Self {
                architecture,
                image_size,
                image_features: 1000,
                wrench_features: 100,
                hidden: 1000,
            },
            Architecture::Compact => Self {
                architecture,
                image_size,
                image_features: 128,
                wrench_features: 100,
                hidden: 128,
            },
        }
    }
}

fn conv(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    bias: bool,
    d: &Device,
) -> Conv2d {
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_bias(bias)
        .init(d)
}

/// A 2-D convolution, the same computation as `conv.forward`. On burn flex, a patchify
/// convolution (kernel = stride, no padding) goes as one matrix product per image over the
/// permuted input, the weight broadcast over the batch: its backward pass is then two matrix
/// products, where flex's own convolution backward computes the weight gradient as a
/// convolution with the batch as channels. Batched per image, the product lands in NCHW order
/// (one product over the whole batch leaves the channels outermost, and the batch norm and
/// the convolution after it then read a strided view). Other backends keep their own
/// convolution: LibTorch's (oneDNN) is faster than the product there (docs/benchmarks.md).
/// (The general im2col by strided slices was measured no faster than flex's convolution: the
/// slices' backward costs what the products save.)
pub fn conv_forward(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let [cout, cin, kh, kw] = conv.weight.dims();
    let [n, _, h, w] = x.dims();
    let patchify = matches!(
        conv.padding,
        PaddingConfig2d::Valid | PaddingConfig2d::Explicit(0, 0, 0, 0)
    ) && conv.stride == [kh, kw]
        && conv.dilation == [1, 1]
        && conv.groups == 1
        && h % kh == 0
        && w % kw == 0;
    if !patchify || x.device().inner() != Device::flex() {
        return conv.forward(x);
    }
    let (ho, wo) = (h / kh, w / kw);
    // Per image, rows in the weight's (cin, kh, kw) order and one column per output pixel.
    let cols = x
        .reshape([n, cin, ho, kh, wo, kw])
        .permute([0, 1, 3, 5, 2, 4])
        .reshape([n, cin * kh * kw, ho * wo]);
    let weight: Tensor<3> = conv.weight.val().reshape([1, cout, cin * kh * kw]);
    let mut out = weight.matmul(cols);
    if let Some(b) = &conv.bias {
        out = out + b.val().reshape([1, cout, 1]);
    }
    out.reshape([n, cout, ho, wo])
}

/// Conv → batch norm → ReLU.
#[derive(Module, Debug)]
pub struct ConvBn {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

impl ConvBn {
    fn new(cin: usize, cout: usize, k: usize, stride: usize, pad: usize, d: &Device) -> Self {
        Self {
            conv: conv(cin, cout, k, stride, pad, false, d),
            bn: BatchNormConfig::new(cout).init(d),
        }
    }

    /// Without the ReLU (ResNet adds the shortcut first).
    pub fn forward_linear(&self, x: Tensor<4>) -> Tensor<4> {
        self.bn.forward(conv_forward(&self.conv, x))
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.forward_linear(x))
    }
}

/// Three strided conv layers (a 4×4/4 patchify stem, two 3×3/2), 2×2 average pooling, a linear
/// layer.
#[derive(Module, Debug)]
pub struct CompactCnn {
    pub layers: Vec<ConvBn>,
    pub fc: Linear,
}

impl CompactCnn {
    pub fn new(out: usize, d: &Device) -> Self {
        // (in, out, kernel, stride, padding): a 4×4/4 patchify stem, then two 3×3/2 convs.
        let spec = [(3, 32, 4, 4, 0), (32, 64, 3, 2, 1), (64, 64, 3, 2, 1)];
        Self {
            layers: spec
                .iter()
                .map(|&(i, o, k, s, p)| ConvBn::new(i, o, k, s, p, d))
                .collect(),
            fc: LinearConfig::new(64 * 4, out).init(d),
        }
    }

    pub fn forward(&self, mut x: Tensor<4>) -> Tensor<2> {
        for l in &self.layers {
            x = l.forward(x);
        }
        // 2×2 average pooling of the last map keeps coarse layout (where things are), which a
        // global average would throw away; flatten 64 × 2 × 2. One pooling op each way (what
        // PyTorch's adaptive pooling runs), not two reductions.
        let [b, c, h, w] = x.dims();
        let window = [h / 2, w / 2];
        let x = AvgPool2dConfig::new(window)
            .with_strides(window)
            .init()
            .forward(x);
        relu(self.fc.forward(x.reshape([b, c * 4])))
    }
}

pub fn max_pool() -> MaxPool2d {
    MaxPool2dConfig::new([3, 3])
        .with_strides([2, 2])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init()
}

#[derive(Module, Debug)]
pub struct BasicBlock {
    pub a: ConvBn,
    pub b: ConvBn,
    pub down: Option<ConvBn>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, d: &Device) -> Self {
        Self {
            a: ConvBn::new(cin, cout, 3, stride, 1, d),
            b: ConvBn::new(cout, cout, 3, 1, 1, d),
            down: (stride != 1 || cin != cout).then(|| ConvBn::new(cin, cout, 1, stride, 0, d)),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let shortcut = match &self.down {
            Some(d) => d.forward_linear(x.clone()),
            None => x.clone(),
        };
        relu(self.b.forward_linear(self.a.forward(x)) + shortcut)
    }
}

/// ResNet-18 (He et al.), as torchvision builds it, with its 1000-d output layer.
#[derive(Module, Debug)]
pub struct ResNet18 {
    pub stem: ConvBn,
    pub blocks: Vec<BasicBlock>,
    pub fc: Linear,
}

impl ResNet18 {
    pub fn new(out: usize, d: &Device) -> Self {
        let mut blocks = Vec::new();
        let mut cin = 64;
        for (i, cout) in [64, 128, 256, 512].into_iter().enumerate() {
            let stride = if i == 0 { 1 } else { 2 };
            blocks.push(BasicBlock::new(cin, cout, stride, d));
            blocks.push(BasicBlock::new(cout, cout, 1, d));
            cin = cout;
        }
        Self {
            stem: ConvBn::new(3, 64, 7, 2, 3, d),
            blocks,
            fc: LinearConfig::new(512, out).init(d),
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let mut x = max_pool().forward(self.stem.forward(x));
        for b in &self.blocks {
            x = b.forward(x);
        }
        let [bsz, c, _, _] = x.dims();
        let x = x.mean_dim(3).mean_dim(2).reshape([bsz, c]);
        relu(self.fc.forward(x))
    }
}

/// Force-torque → 100-d embedding.
#[derive(Module, Debug)]
pub struct WrenchMlp {
    pub l1: Linear,
    pub l2: Linear,
}

impl WrenchMlp {
    fn new(out: usize, d: &Device) -> Self {
        Self {
            l1: LinearConfig::new(6, 64).init(d),
            l2: LinearConfig::new(64, out).init(d),
        }
    }

    pub fn forward(&self, w: Tensor<2>) -> Tensor<2> {
        relu(self.l2.forward(relu(self.l1.forward(w))))
    }
}

/// An LSTM with its four gates packed in one matrix, PyTorch's order (i, f, g, o): the input
/// projection of a whole sequence is one matmul, and the export reorders the chunks to ONNX's
/// (i, o, f, c).
#[derive(Module, Debug)]
pub struct PackedLstm {
    /// x → 4H (with the input bias).
    pub wx: Linear,
    /// h → 4H (with the recurrent bias).
    pub wh: Linear,
    pub hidden: usize,
}

impl PackedLstm {
    fn new(input: usize, hidden: usize, d: &Device) -> Self {
        Self {
            wx: LinearConfig::new(input, 4 * hidden).init(d),
            wh: LinearConfig::new(hidden, 4 * hidden).init(d),
            hidden,
        }
    }

    /// `x`: [batch, seq ≥ 1, input] → hidden states [batch, seq, H] and the final (h, c); no
    /// `state` is the zero state. The graph is kept small, each op being a node burn's autodiff
    /// walks back: both biases added once to the sequence's input projection, one sigmoid over
    /// the packed gates, no recurrent term from the zero state (LibTorch's compact step 1–4%
    /// faster than the textbook cell's graph; docs/benchmarks.md).
    pub fn forward(
        &self,
        x: Tensor<3>,
        state: Option<(Tensor<2>, Tensor<2>)>,
    ) -> (Tensor<3>, (Tensor<2>, Tensor<2>)) {
        #[cfg(feature = "tch")]
        let x = match self.libtorch_sequence(x, state.is_none()) {
            Ok(done) => return done,
            Err(x) => x,
        };
        let [b, t, _] = x.dims();
        let hd = self.hidden;
        let h4 = 4 * hd;
        // Both biases added once, to the whole sequence's input projection.
        let bias = match (&self.wx.bias, &self.wh.bias) {
            (Some(bx), Some(bh)) => Some(bx.val() + bh.val()),
            (Some(b), None) | (None, Some(b)) => Some(b.val()),
            (None, None) => None,
        };
        let zx = burn::tensor::module::linear(x, self.wx.weight.val(), bias); // [b, t, 4H]
        let mut hc = state;
        let mut outs = Vec::with_capacity(t);
        for step in 0..t {
            let zs = zx.clone().narrow(1, step, 1).reshape([b, h4]);
            // From a zero state (no `state` given) the first step has no recurrent term.
            let z = match &hc {
                Some((h, _)) => zs + h.clone().matmul(self.wh.weight.val()),
                None => zs,
            };
            // One sigmoid over the packed gates (i, f, o read from it), tanh of the candidate.
            let s = sigmoid(z.clone());
            let i = s.clone().narrow(1, 0, hd);
            let o = s.clone().narrow(1, 3 * hd, hd);
            let cand = tanh(z.narrow(1, 2 * hd, hd));
            let c = match hc {
                Some((_, c)) => s.narrow(1, hd, hd) * c + i * cand,
                None => i * cand,
            };
            let h = o * tanh(c.clone());
            outs.push(h.clone().unsqueeze_dim(1));
            hc = Some((h, c));
        }
        let (h, c) = hc.expect("at least one step");
        (Tensor::cat(outs, 1), (h, c))
    }

    /// On LibTorch, from the zero state with both biases: the whole sequence as one op, ATen's
    /// `lstm` (what `torch.nn.LSTM` runs), under autodiff with LibTorch's backward; `x` back
    /// otherwise.
    #[cfg(feature = "tch")]
    #[allow(clippy::type_complexity, clippy::result_large_err)]
    fn libtorch_sequence(
        &self,
        x: Tensor<3>,
        from_zero: bool,
    ) -> Result<(Tensor<3>, (Tensor<2>, Tensor<2>)), Tensor<3>> {
        let (Some(bx), Some(bh), true) = (&self.wx.bias, &self.wh.bias, from_zero) else {
            return Err(x);
        };
        let [b, t, _] = x.dims();
        let inputs = (
            x,
            self.wx.weight.val(),
            self.wh.weight.val(),
            bx.val(),
            bh.val(),
        );
        let out = crate::libtorch_lstm::sequence(inputs).map_err(|(x, ..)| x)?;
        let hs = out.clone().narrow(1, 0, t);
        let h = hs.clone().narrow(1, t - 1, 1).reshape([b, self.hidden]);
        let c = out.narrow(1, t, 1).reshape([b, self.hidden]);
        Ok((hs, (h, c)))
    }
}

/// The MILES policy: image encoder + force MLP → LSTM → 7 outputs (translation, rotation,
/// gripper), each in the [-1, 1] normalised action space.
#[derive(Module, Debug)]
pub struct BcPolicy {
    pub compact: Option<CompactCnn>,
    pub resnet: Option<ResNet18>,
    pub wrench: WrenchMlp,
    pub lstm: PackedLstm,
    pub translation: Linear,
    pub rotation: Linear,
    pub gripper: Linear,
}

impl BcPolicy {
    pub fn new(cfg: &PolicyConfig, d: &Device) -> Self {
        let (compact, resnet) = match cfg.architecture {
            Architecture::Compact => (Some(CompactCnn::new(cfg.image_features, d)), None),
            Architecture::MilesResnet18 => (None, Some(ResNet18::new(cfg.image_features, d))),
        };
        Self {
            compact,
            resnet,
            wrench: WrenchMlp::new(cfg.wrench_features, d),
            lstm: PackedLstm::new(cfg.image_features + cfg.wrench_features, cfg.hidden, d),
            translation: LinearConfig::new(cfg.hidden, 3).init(d),
            rotation: LinearConfig::new(cfg.hidden, 3).init(d),
            gripper: LinearConfig::new(cfg.hidden, 1).init(d),
        }
    }

    pub fn encode_image(&self, x: Tensor<4>) -> Tensor<2> {
        match (&self.compact, &self.resnet) {
            (Some(c), _) => c.forward(x),
            (_, Some(r)) => r.forward(x),
            _ => unreachable!("a policy has one image encoder"),
        }
    }

    /// `images`: [batch, seq, 3, S, S] (normalised), `wrench`: [batch, seq, 6] (standardised)
    /// → actions [batch, seq, 7] and the final LSTM state.
    pub fn forward(
        &self,
        images: Tensor<5>,
        wrench: Tensor<3>,
        state: Option<(Tensor<2>, Tensor<2>)>,
    ) -> (Tensor<3>, (Tensor<2>, Tensor<2>)) {
        let [b, t, ch, h, w] = images.dims();
        let img = self.encode_image(images.reshape([b * t, ch, h, w]));
        let wr = self.wrench.forward(wrench.reshape([b * t, 6]));
        let feat = Tensor::cat(vec![img, wr], 1);
        let f = feat.dims()[1];
        let (hs, state) = self.lstm.forward(feat.reshape([b, t, f]), state);
        let hs = hs.reshape([b * t, self.lstm.hidden]);
        let out = Tensor::cat(
            vec![
                self.translation.forward(hs.clone()),
                self.rotation.forward(hs.clone()),
                self.gripper.forward(hs),
            ],
            1,
        );
        (out.reshape([b, t, 7]), state)
    }
}

/// Sizes of Self-Replay's keypoint network.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DsaeConfig {
    pub image_size: usize,
    pub keypoints: usize,
    pub stages: usize,
    /// The side of the image the decoder reconstructs.
    pub recon_size: usize,
    /// Its channels: 1 (grayscale) or 3 (RGB, what the seed's "L2 loss in image space" says).
    pub recon_channels: usize,
    /// One reaching head and one "reached" head per stage (the seed trains a network per
    /// stage), chosen by the stage — the label in training, the stage head's argmax at test
    /// time; `false` (the default) shares one of each across the stages.
    pub per_stage_heads: bool,
}

impl Default for DsaeConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            keypoints: 8,
            stages: 2,
            recon_size: 16,
            recon_channels: 1,
            per_stage_heads: false,
        }
    }
}

/// Deep spatial autoencoder (Finn et al. 2016), as Self-Replay uses it: three convs, a spatial
/// soft-argmax per channel → K (x, y) keypoints; a linear decoder reconstructs a small grayscale
/// (or RGB) image from them; MLP heads (one hidden layer of 64) read the keypoints for the reaching
/// action, the stage and "bottleneck reached". With per-stage heads the action and "reached"
/// MLPs exist once per stage and the stage picks which one answers.
#[derive(Module, Debug)]
pub struct Dsae {
    pub c1: ConvBn,
    pub c2: ConvBn,
    pub c3: Conv2d,
    pub decoder: Linear,
    /// One per stage, or one shared (`per_stage_heads: false`).
    pub action1: Vec<Linear>,
    pub action2: Vec<Linear>,
    pub stage1: Linear,
    pub stage: Linear,
    pub reached1: Vec<Linear>,
    pub reached: Vec<Linear>,
    pub keypoints: usize,
    pub recon_size: usize,
    pub recon_channels: usize,
}

/// What the keypoint network produces for a batch.
pub struct DsaeOutput {
    /// [b, 2K] in [-1, 1] (x then y per keypoint).
    pub keypoints: Tensor<2>,
    /// [b, channels·recon²] in [0, 1] (before clamping), channel-major.
    pub reconstruction: Tensor<2>,
    /// [b, 7] normalised reaching action.
    pub action: Tensor<2>,
    /// [b, stages] logits.
    pub stage_logits: Tensor<2>,
    /// [b, 1] logit.
    pub reached_logit: Tensor<2>,
}

impl Dsae {
    pub fn new(cfg: &DsaeConfig, d: &Device) -> Self {
        let k = cfg.keypoints;
        let n = if cfg.per_stage_heads { cfg.stages } else { 1 };
        let heads = |c: LinearConfig| (0..n).map(|_| c.init(d)).collect::<Vec<_>>();
        Self {
            // 64² → 32² → 16²: keypoints are soft-argmax positions, finer than the map's cells,
            // and the 16² map trains 3× faster than a 32² one on the CPU.
            c1: ConvBn::new(3, 32, 4, 2, 1, d),
            c2: ConvBn::new(32, 32, 3, 2, 1, d),
            c3: conv(32, k, 3, 1, 1, true, d),
            decoder: LinearConfig::new(2 * k, cfg.recon_channels * cfg.recon_size * cfg.recon_size)
                .init(d),
            // Two hidden layers of 128 reached no better than one of 64 on pick_and_place.
            action1: heads(LinearConfig::new(2 * k, 64)),
            action2: heads(LinearConfig::new(64, 7)),
            stage1: LinearConfig::new(2 * k, 64).init(d),
            stage: LinearConfig::new(64, cfg.stages).init(d),
            reached1: heads(LinearConfig::new(2 * k, 64)),
            reached: heads(LinearConfig::new(64, 1)),
            keypoints: k,
            recon_size: cfg.recon_size,
            recon_channels: cfg.recon_channels,
        }
    }

    /// The coordinate grid of an `n × n` map, in [-1, 1] (pixel centres).
    pub fn grid(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| -1.0 + (2 * i + 1) as f32 / n as f32)
            .collect()
    }

    /// The outputs, the per-stage heads chosen by the stage head's argmax (as the ONNX export
    /// does).
    pub fn forward(&self, x: Tensor<4>) -> DsaeOutput {
        self.forward_with_stage(x, None)
    }

    /// The outputs, the per-stage heads chosen by `stage_onehot` ([b, stages]; training passes
    /// the labels) or, without it, by the stage head's argmax.
    pub fn forward_with_stage(&self, x: Tensor<4>, stage_onehot: Option<Tensor<2>>) -> DsaeOutput {
        let f = self.c3.forward(self.c2.forward(self.c1.forward(x)));
        let [b, k, h, w] = f.dims();
        let p = softmax(f.reshape([b, k, h * w]), 2);
        let device = p.device();
        let xs: Vec<f32> = (0..h * w).map(|i| Self::grid(w)[i % w]).collect();
        let ys: Vec<f32> = (0..h * w).map(|i| Self::grid(h)[i / w]).collect();
        let coords =
            Tensor::<2>::from_data(TensorData::new([xs, ys].concat(), [2, h * w]), &device)
                .transpose(); // [hw, 2]
        // [b, k, hw] × [hw, 2] → [b, k, 2] → x…, y… per keypoint.
        let kp = p.matmul(coords.unsqueeze_dim::<3>(0).repeat_dim(0, b));
        let kp = kp.swap_dims(1, 2).reshape([b, 2 * k]);
        let stage_logits = self.stage.forward(relu(self.stage1.forward(kp.clone())));
        let pick = match (self.action1.len(), stage_onehot) {
            (1, _) => None,
            (_, Some(onehot)) => Some(onehot),
            (_, None) => Some(argmax_onehot(&stage_logits)),
        };
        let action = select(heads(&self.action1, &self.action2, &kp), pick.clone());
        let reached_logit = select(heads(&self.reached1, &self.reached, &kp), pick);
        DsaeOutput {
            reconstruction: self.decoder.forward(kp.clone()),
            action,
            stage_logits,
            reached_logit,
            keypoints: kp,
        }
    }
}

/// Every head's output: two linear layers with a ReLU between, one pair per head.
fn heads(l1: &[Linear], l2: &[Linear], x: &Tensor<2>) -> Vec<Tensor<2>> {
    l1.iter()
        .zip(l2)
        .map(|(a, b)| b.forward(relu(a.forward(x.clone()))))
        .collect()
}

/// One row per sample: 1 at the largest logit, 0 elsewhere (computed on the host: it is not
/// differentiated, and it keeps ties and NaN handling explicit).
fn argmax_onehot(logits: &Tensor<2>) -> Tensor<2> {
    let [b, s] = logits.dims();
    let v: Vec<f32> = logits
        .clone()
        .into_data()
        .convert::<f32>()
        .try_to_vec()
        .expect("f32 logits");
    let mut onehot = vec![0f32; b * s];
    for (i, row) in v.chunks(s).enumerate() {
        let best = (0..s)
            .max_by(|a, c| row[*a].total_cmp(&row[*c]))
            .unwrap_or(0);
        onehot[i * s + best] = 1.0;
    }
    Tensor::from_data(TensorData::new(onehot, [b, s]), &logits.device())
}

/// The one head's output, or the per-stage outputs ([b, n] each) weighted by `pick` ([b, S]).
fn select(outputs: Vec<Tensor<2>>, pick: Option<Tensor<2>>) -> Tensor<2> {
    match pick {
        None => outputs.into_iter().next().expect("one head"),
        Some(pick) => {
            let [b, n] = outputs[0].dims();
            let s = outputs.len();
            // [b, S, n] · [b, S, 1] summed over S.
            let all = Tensor::stack::<3>(outputs, 1);
            (all * pick.reshape([b, s, 1])).sum_dim(1).reshape([b, n])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn lstm_and_input(t: usize) -> (PackedLstm, Tensor<3>) {
        let device = Device::default();
        device.seed(7);
        let lstm = PackedLstm::new(5, 4, &device);
        let x = Tensor::random([3, t, 5], Distribution::Normal(0.0, 1.0), &device);
        (lstm, x)
    }

    fn assert_close<const D: usize>(a: Tensor<D>, b: Tensor<D>) {
        let diff = (a - b).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "max abs difference {diff}");
    }

    /// The textbook cell, PyTorch's gate order (i, f, g, o), each bias added at every step.
    fn reference_step(
        l: &PackedLstm,
        x: Tensor<2>,
        (h, c): (Tensor<2>, Tensor<2>),
    ) -> (Tensor<2>, Tensor<2>) {
        let g = (l.wx.forward(x) + l.wh.forward(h)).chunk(4, 1);
        let (i, f) = (sigmoid(g[0].clone()), sigmoid(g[1].clone()));
        let (cand, o) = (tanh(g[2].clone()), sigmoid(g[3].clone()));
        let c = f * c + i * cand;
        (o * tanh(c.clone()), c)
    }

    /// The patchify product is the convolution, forward and all gradients, with and without a
    /// bias.
    #[test]
    fn the_patchify_product_is_the_convolution() {
        // The product is flex's path; the other backends run the convolution itself.
        let device = Device::flex().autodiff();
        device.seed(3);
        for bias in [false, true] {
            let c = conv(3, 5, 4, 4, 0, bias, &device);
            let x = Tensor::<4>::random([2, 3, 8, 12], Distribution::Normal(0.0, 1.0), &device)
                .require_grad();
            let (ours, theirs) = (conv_forward(&c, x.clone()), c.forward(x.clone()));
            assert_eq!(ours.dims(), [2, 5, 2, 3]);
            assert_close(ours.clone(), theirs.clone());
            let weights =
                Tensor::<4>::random([2, 5, 2, 3], Distribution::Normal(0.0, 1.0), &device);
            let g_ours = (ours * weights.clone()).sum().backward();
            let g_theirs = (theirs * weights).sum().backward();
            assert_close(x.grad(&g_ours).unwrap(), x.grad(&g_theirs).unwrap());
            assert_close(
                c.weight.grad(&g_ours).unwrap(),
                c.weight.grad(&g_theirs).unwrap(),
            );
            if let Some(b) = &c.bias {
                assert_close(b.grad(&g_ours).unwrap(), b.grad(&g_theirs).unwrap());
            }
        }
    }

    #[test]
    fn the_packed_lstm_is_the_textbook_cell() {
        let (lstm, x) = lstm_and_input(6);
        let device = x.device();
        let state = (
            Tensor::random([3, 4], Distribution::Normal(0.0, 1.0), &device),
            Tensor::random([3, 4], Distribution::Normal(0.0, 1.0), &device),
        );
        for initial in [None, Some(state)] {
            let (hs, (h, c)) = lstm.forward(x.clone(), initial.clone());
            let mut s = initial.unwrap_or_else(|| {
                (
                    Tensor::zeros([3, 4], &device),
                    Tensor::zeros([3, 4], &device),
                )
            });
            for step in 0..6 {
                let xt = x.clone().narrow(1, step, 1).reshape([3, 5]);
                s = reference_step(&lstm, xt, s);
                assert_close(hs.clone().narrow(1, step, 1).reshape([3, 4]), s.0.clone());
            }
            assert_close(h, s.0);
            assert_close(c, s.1);
        }
    }

    #[test]
    fn a_sequence_split_in_two_carries_its_state() {
        let (lstm, x) = lstm_and_input(8);
        let (whole, (h, c)) = lstm.forward(x.clone(), None);
        let (first, state) = lstm.forward(x.clone().narrow(1, 0, 3), None);
        let (second, (h2, c2)) = lstm.forward(x.narrow(1, 3, 5), Some(state));
        assert_close(whole, Tensor::cat(vec![first, second], 1));
        assert_close(h, h2);
        assert_close(c, c2);
    }
}

//! ONNX export, written on `onnx-ir`'s protobuf types (burn's maintained ONNX crate): every
//! module of [`crate::nets`] emits the nodes of its own forward pass, weights as initializers,
//! the batch dimension symbolic.
//!
//! The BC policy is exported as one control step — image [B,3,S,S], standardised wrench [B,6],
//! LSTM state h/c [1,B,H] in; action [B,7] and the new state out — because that is how a
//! closed-loop controller calls it; the perception service carries the state between steps.
//! The ONNX LSTM's gate order is i, o, f, c while ours (PyTorch's) is i, f, g, o: the weight
//! chunks are reordered [0, 3, 1, 2].

use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, Linear};
use burn::prelude::*;
use onnx_ir::{
    AttributeProto, AttributeType, GraphProto, Message, ModelProto, NodeProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
};
use protobuf::{EnumOrUnknown, MessageField};

use crate::nets::{
    BasicBlock, BcPolicy, CompactCnn, ConvBn, Dsae, PackedLstm, ResNet18, WrenchMlp,
};

const FLOAT: i32 = 1;
const INT64: i32 = 7;
pub const OPSET: i64 = 17;

/// Names of the policy graph's inputs and outputs (what the manifest points at).
pub mod names {
    pub const IMAGE: &str = "image";
    pub const WRENCH: &str = "wrench";
    pub const H_IN: &str = "h_in";
    pub const C_IN: &str = "c_in";
    pub const ACTION: &str = "action";
    pub const H_OUT: &str = "h_out";
    pub const C_OUT: &str = "c_out";
    pub const KEYPOINTS: &str = "keypoints";
    pub const STAGE: &str = "stage_logits";
    pub const REACHED: &str = "reached_logit";
    pub const RECONSTRUCTION: &str = "reconstruction";
}

fn floats(t: Tensor<1>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 tensor")
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 tensor")
}

/// An ONNX graph under construction.
pub struct Graph {
    g: GraphProto,
    counter: usize,
}

impl Graph {
    pub fn new(name: &str) -> Self {
        let mut g = GraphProto::new();
        g.name = name.into();
        Self { g, counter: 0 }
    }

    fn fresh(&mut self, base: &str) -> String {
        self.counter += 1;
        format!("{base}_{}", self.counter)
    }

    pub fn initializer(&mut self, name: &str, dims: &[usize], data: Vec<f32>) -> String {
        assert_eq!(dims.iter().product::<usize>(), data.len(), "{name}");
        let mut t = TensorProto::new();
        t.name = self.fresh(name);
        t.dims = dims.iter().map(|d| *d as i64).collect();
        t.data_type = FLOAT;
        t.float_data = data;
        let n = t.name.clone();
        self.g.initializer.push(t);
        n
    }

    pub fn ints(&mut self, name: &str, data: &[i64]) -> String {
        let mut t = TensorProto::new();
        t.name = self.fresh(name);
        t.dims = vec![data.len() as i64];
        t.data_type = INT64;
        t.int64_data = data.to_vec();
        let n = t.name.clone();
        self.g.initializer.push(t);
        n
    }

    /// Adds a node and returns its first output's name.
    pub fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        outputs: usize,
        attrs: Vec<AttributeProto>,
    ) -> Vec<String> {
        let mut n = NodeProto::new();
        n.op_type = op.into();
        n.name = self.fresh(op);
        n.input = inputs.iter().map(|s| s.to_string()).collect();
        n.output = (0..outputs).map(|i| format!("{}_out{i}", n.name)).collect();
        n.attribute = attrs;
        let out = n.output.clone();
        self.g.node.push(n);
        out
    }

    pub fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        self.node(op, inputs, 1, attrs).remove(0)
    }

    /// Renames a node output to a graph output name.
    pub fn output(&mut self, value: &str, name: &str, dims: &[Dim]) {
        for n in &mut self.g.node {
            for o in &mut n.output {
                if o == value {
                    *o = name.into();
                }
            }
            for i in &mut n.input {
                if i == value {
                    *i = name.into();
                }
            }
        }
        self.g.output.push(value_info(name, dims));
    }

    pub fn input(&mut self, name: &str, dims: &[Dim]) {
        self.g.input.push(value_info(name, dims));
    }

    /// The image input every network here takes: [B, 3, size, size].
    pub fn image_input(&mut self, size: usize) {
        let d = [
            Dim::Batch,
            Dim::Fixed(3),
            Dim::Fixed(size),
            Dim::Fixed(size),
        ];
        self.input(names::IMAGE, &d);
    }

    pub fn into_model(self, producer: &str) -> ModelProto {
        let mut m = ModelProto::new();
        m.ir_version = 8;
        m.producer_name = producer.into();
        m.producer_version = env!("CARGO_PKG_VERSION").into();
        m.opset_import.push(Default::default());
        m.opset_import[0].domain = String::new();
        m.opset_import[0].version = OPSET;
        m.graph = MessageField::some(self.g);
        m
    }

    // --- the layers ---

    pub fn linear(&mut self, l: &Linear, x: &str) -> String {
        let [i, o] = l.weight.val().dims();
        let w = self.initializer("linear_w", &[i, o], values(l.weight.val()));
        let y = self.op("MatMul", &[x, &w], vec![]);
        match &l.bias {
            Some(b) => {
                let b = self.initializer("linear_b", &[o], floats(b.val()));
                self.op("Add", &[&y, &b], vec![])
            }
            None => y,
        }
    }

    pub fn relu(&mut self, x: &str) -> String {
        self.op("Relu", &[x], vec![])
    }

    /// `Dsae`'s heads: one two-layer MLP, or one per stage with the output of the stage whose
    /// logit is largest (one-hot of the argmax × the stacked outputs, summed over stages).
    pub fn stage_heads(&mut self, l1: &[Linear], l2: &[Linear], x: &str, stage: &str) -> String {
        let outs: Vec<String> = l1
            .iter()
            .zip(l2)
            .map(|(a, b)| {
                let h = self.linear(a, x);
                let h = self.relu(&h);
                self.linear(b, &h)
            })
            .collect();
        if outs.len() == 1 {
            return outs[0].clone();
        }
        let axes1 = self.ints("axes1", &[1]);
        let axes2 = self.ints("axes2", &[2]);
        let stacked: Vec<String> = outs
            .iter()
            .map(|o| self.op("Unsqueeze", &[o, &axes1], vec![]))
            .collect();
        let refs: Vec<&str> = stacked.iter().map(String::as_str).collect();
        let all = self.op("Concat", &refs, vec![int_attr("axis", 1)]); // [B, S, n]
        let best = self.op(
            "ReduceMax",
            &[stage],
            vec![ints_attr("axes", &[1]), int_attr("keepdims", 1)],
        );
        let is_best = self.op("Equal", &[stage, &best], vec![]);
        let onehot = self.op("Cast", &[&is_best], vec![int_attr("to", FLOAT as i64)]);
        let onehot = self.op("Unsqueeze", &[&onehot, &axes2], vec![]); // [B, S, 1]
        let picked = self.op("Mul", &[&all, &onehot], vec![]);
        self.op(
            "ReduceSum",
            &[&picked, &axes1],
            vec![int_attr("keepdims", 0)],
        )
    }

    pub fn conv(&mut self, c: &Conv2d, x: &str) -> String {
        let dims = c.weight.val().dims();
        let w = self.initializer("conv_w", &dims, values(c.weight.val()));
        let (pt, pl, pb, pr) = match c.padding {
            burn::nn::PaddingConfig2d::Explicit(t, l, b, r) => (t, l, b, r),
            burn::nn::PaddingConfig2d::Valid => (0, 0, 0, 0),
            burn::nn::PaddingConfig2d::Same => panic!("export needs explicit padding"),
        };
        let attrs = vec![
            ints_attr("kernel_shape", &[dims[2] as i64, dims[3] as i64]),
            ints_attr("strides", &[c.stride[0] as i64, c.stride[1] as i64]),
            ints_attr("pads", &[pt as i64, pl as i64, pb as i64, pr as i64]),
        ];
        match &c.bias {
            Some(b) => {
                let b = self.initializer("conv_b", &[dims[0]], floats(b.val()));
                self.op("Conv", &[x, &w, &b], attrs)
            }
            None => self.op("Conv", &[x, &w], attrs),
        }
    }

    pub fn batch_norm(&mut self, bn: &BatchNorm, x: &str) -> String {
        let [n] = bn.gamma.val().dims();
        let s = self.initializer("bn_scale", &[n], floats(bn.gamma.val()));
        let b = self.initializer("bn_bias", &[n], floats(bn.beta.val()));
        let m = self.initializer("bn_mean", &[n], floats(bn.running_mean.value()));
        let v = self.initializer("bn_var", &[n], floats(bn.running_var.value()));
        self.op(
            "BatchNormalization",
            &[x, &s, &b, &m, &v],
            vec![float_attr("epsilon", bn.epsilon as f32)],
        )
    }

    pub fn conv_bn(&mut self, c: &ConvBn, x: &str, relu: bool) -> String {
        let y = self.conv(&c.conv, x);
        let y = self.batch_norm(&c.bn, &y);
        if relu { self.relu(&y) } else { y }
    }

    pub fn max_pool(&mut self, x: &str) -> String {
        self.op(
            "MaxPool",
            &[x],
            vec![
                ints_attr("kernel_shape", &[3, 3]),
                ints_attr("strides", &[2, 2]),
                ints_attr("pads", &[1, 1, 1, 1]),
            ],
        )
    }

    pub fn compact(&mut self, net: &CompactCnn, x: &str, image_size: usize) -> String {
        let mut y = x.to_string();
        for l in &net.layers {
            y = self.conv_bn(l, &y, true);
        }
        // The last map is image_size / 16 on a side; average it into 2 × 2 cells.
        let cell = (image_size / 16 / 2) as i64;
        let y = self.op(
            "AveragePool",
            &[&y],
            vec![
                ints_attr("kernel_shape", &[cell, cell]),
                ints_attr("strides", &[cell, cell]),
            ],
        );
        let y = self.op("Flatten", &[&y], vec![int_attr("axis", 1)]);
        let y = self.linear(&net.fc, &y);
        self.relu(&y)
    }

    fn basic_block(&mut self, b: &BasicBlock, x: &str) -> String {
        let shortcut = match &b.down {
            Some(d) => self.conv_bn(d, x, false),
            None => x.to_string(),
        };
        let y = self.conv_bn(&b.a, x, true);
        let y = self.conv_bn(&b.b, &y, false);
        let y = self.op("Add", &[&y, &shortcut], vec![]);
        self.relu(&y)
    }

    pub fn resnet(&mut self, net: &ResNet18, x: &str) -> String {
        let y = self.conv_bn(&net.stem, x, true);
        let mut y = self.max_pool(&y);
        for b in &net.blocks {
            y = self.basic_block(b, &y);
        }
        let y = self.op("GlobalAveragePool", &[&y], vec![]);
        let y = self.op("Flatten", &[&y], vec![int_attr("axis", 1)]);
        let y = self.linear(&net.fc, &y);
        self.relu(&y)
    }

    pub fn wrench_mlp(&mut self, m: &WrenchMlp, x: &str) -> String {
        let y = self.linear(&m.l1, x);
        let y = self.relu(&y);
        let y = self.linear(&m.l2, &y);
        self.relu(&y)
    }

    /// One ONNX LSTM node over `x` [seq, B, I]; returns (Y_h, Y_c), each [1, B, H].
    pub fn lstm(&mut self, l: &PackedLstm, x: &str, h0: &str, c0: &str) -> (String, String) {
        let hs = l.hidden;
        let [input, _] = l.wx.weight.val().dims();
        // Ours: weight [in, 4H] with chunks (i, f, g, o) along the output axis; ONNX wants
        // W [1, 4H, in] with chunks (i, o, f, c).
        let reorder_t = |w: Vec<f32>, rows: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(w.len());
            for chunk in [0usize, 3, 1, 2] {
                for gate_row in 0..hs {
                    let col = chunk * hs + gate_row;
                    out.extend((0..rows).map(|r| w[r * 4 * hs + col]));
                }
            }
            out
        };
        let reorder_b = |b: Vec<f32>| -> Vec<f32> {
            [0usize, 3, 1, 2]
                .iter()
                .flat_map(|c| b[c * hs..(c + 1) * hs].to_vec())
                .collect()
        };
        let w = reorder_t(values(l.wx.weight.val()), input);
        let r = reorder_t(values(l.wh.weight.val()), hs);
        let bx =
            l.wx.bias
                .as_ref()
                .map_or(vec![0.0; 4 * hs], |b| floats(b.val()));
        let bh =
            l.wh.bias
                .as_ref()
                .map_or(vec![0.0; 4 * hs], |b| floats(b.val()));
        let mut bias = reorder_b(bx);
        bias.extend(reorder_b(bh));
        let w = self.initializer("lstm_W", &[1, 4 * hs, input], w);
        let r = self.initializer("lstm_R", &[1, 4 * hs, hs], r);
        let b = self.initializer("lstm_B", &[1, 8 * hs], bias);
        let mut outs = self.node(
            "LSTM",
            &[x, &w, &r, &b, "", h0, c0],
            3,
            vec![int_attr("hidden_size", hs as i64)],
        );
        let c = outs.pop().expect("Y_c");
        let h = outs.pop().expect("Y_h");
        (h, c)
    }
}

/// A dimension of a graph input or output.
#[derive(Debug, Clone, Copy)]
pub enum Dim {
    Fixed(usize),
    Batch,
}

fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let mut shape = TensorShapeProto::new();
    for d in dims {
        shape.dim.push(Default::default());
        let last = shape.dim.last_mut().expect("pushed");
        match d {
            Dim::Fixed(n) => last.set_dim_value(*n as i64),
            Dim::Batch => last.set_dim_param("batch".into()),
        }
    }
    let mut t = TypeProto::new();
    let tensor = t.mut_tensor_type();
    tensor.elem_type = FLOAT;
    tensor.shape = MessageField::some(shape);
    let mut v = ValueInfoProto::new();
    v.name = name.into();
    v.type_ = MessageField::some(t);
    v
}

fn attr(name: &str, kind: AttributeType) -> AttributeProto {
    let mut a = AttributeProto::new();
    a.name = name.into();
    a.type_ = EnumOrUnknown::new(kind);
    a
}

fn ints_attr(name: &str, v: &[i64]) -> AttributeProto {
    let mut a = attr(name, AttributeType::INTS);
    a.ints = v.to_vec();
    a
}

fn int_attr(name: &str, v: i64) -> AttributeProto {
    let mut a = attr(name, AttributeType::INT);
    a.i = v;
    a
}

fn float_attr(name: &str, v: f32) -> AttributeProto {
    let mut a = attr(name, AttributeType::FLOAT);
    a.f = v;
    a
}

/// The BC policy as one control step (see the module docs). `model` must be on a device
/// without autodiff (call `.valid()`), so batch norm uses its running statistics.
pub fn export_policy(model: &BcPolicy, image_size: usize) -> Vec<u8> {
    use names::*;
    let mut g = Graph::new("miles_bc_policy");
    let hs = model.lstm.hidden;
    g.image_input(image_size);
    g.input(WRENCH, &[Dim::Batch, Dim::Fixed(6)]);
    g.input(H_IN, &[Dim::Fixed(1), Dim::Batch, Dim::Fixed(hs)]);
    g.input(C_IN, &[Dim::Fixed(1), Dim::Batch, Dim::Fixed(hs)]);
    let img = match (&model.compact, &model.resnet) {
        (Some(c), _) => g.compact(c, IMAGE, image_size),
        (_, Some(r)) => g.resnet(r, IMAGE),
        _ => unreachable!("a policy has one image encoder"),
    };
    let wr = g.wrench_mlp(&model.wrench, WRENCH);
    let feat = g.op("Concat", &[&img, &wr], vec![int_attr("axis", 1)]);
    let axes0 = g.ints("axes0", &[0]);
    let seq = g.op("Unsqueeze", &[&feat, &axes0], vec![]); // [1, B, F]
    let (h, c) = g.lstm(&model.lstm, &seq, H_IN, C_IN);
    let hb = g.op("Squeeze", &[&h, &axes0], vec![]); // [B, H]
    let t = g.linear(&model.translation, &hb);
    let r = g.linear(&model.rotation, &hb);
    let gr = g.linear(&model.gripper, &hb);
    let action = g.op("Concat", &[&t, &r, &gr], vec![int_attr("axis", 1)]);
    g.output(&action, ACTION, &[Dim::Batch, Dim::Fixed(7)]);
    g.output(&h, H_OUT, &[Dim::Fixed(1), Dim::Batch, Dim::Fixed(hs)]);
    g.output(&c, C_OUT, &[Dim::Fixed(1), Dim::Batch, Dim::Fixed(hs)]);
    g.into_model("miles-trainer")
        .write_to_bytes()
        .expect("ONNX model serialises")
}

/// The keypoint network: image [B,3,S,S] → keypoints [B,2K], reaching action [B,7], stage
/// logits [B,stages], reached logit [B,1], reconstruction [B,channels·r²].
pub fn export_dsae(model: &Dsae, image_size: usize, stages: usize) -> Vec<u8> {
    use names::*;
    let mut g = Graph::new("miles_self_replay_dsae");
    g.image_input(image_size);
    let y = g.conv_bn(&model.c1, IMAGE, true);
    let y = g.conv_bn(&model.c2, &y, true);
    let f = g.conv(&model.c3, &y);
    let k = model.keypoints;
    let side = image_size / 4;
    let hw = side * side;
    let shape = g.ints("shape", &[0, k as i64, hw as i64]);
    let flat = g.op("Reshape", &[&f, &shape], vec![]);
    let p = g.op("Softmax", &[&flat], vec![int_attr("axis", 2)]);
    let grid = Dsae::grid(side);
    let mut coords = Vec::with_capacity(hw * 2);
    for i in 0..hw {
        coords.push(grid[i % side]);
        coords.push(grid[i / side]);
    }
    let coords = g.initializer("coords", &[hw, 2], coords);
    let kp = g.op("MatMul", &[&p, &coords], vec![]); // [B, K, 2]
    let kp = g.op("Transpose", &[&kp], vec![ints_attr("perm", &[0, 2, 1])]);
    let kp = g.op("Flatten", &[&kp], vec![int_attr("axis", 1)]); // [B, 2K]
    let recon = g.linear(&model.decoder, &kp);
    let st = g.linear(&model.stage1, &kp);
    let st = g.relu(&st);
    let stage = g.linear(&model.stage, &st);
    let action = g.stage_heads(&model.action1, &model.action2, &kp, &stage);
    let reached = g.stage_heads(&model.reached1, &model.reached, &kp, &stage);
    g.output(&kp, KEYPOINTS, &[Dim::Batch, Dim::Fixed(2 * k)]);
    g.output(&action, ACTION, &[Dim::Batch, Dim::Fixed(7)]);
    g.output(&stage, STAGE, &[Dim::Batch, Dim::Fixed(stages)]);
    g.output(&reached, REACHED, &[Dim::Batch, Dim::Fixed(1)]);
    let r = model.recon_size;
    g.output(
        &recon,
        RECONSTRUCTION,
        &[Dim::Batch, Dim::Fixed(model.recon_channels * r * r)],
    );
    g.into_model("miles-trainer")
        .write_to_bytes()
        .expect("ONNX model serialises")
}

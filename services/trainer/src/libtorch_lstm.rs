//! On LibTorch (`--features tch`), the packed LSTM's whole sequence as one autodiff op: ATen's
//! `lstm` forward, what `torch.nn.LSTM` runs, and LibTorch's own backward through it
//! (vendor/burn-tch/src/lstm.rs), where the cell written in burn's tensor ops records ~10
//! nodes a time step for burn's autodiff to walk back; without autodiff (validation), ATen's
//! forward alone.
#![allow(deprecated)] // burn marks its LibTorch backend deprecated; vendor/ carries a patched copy

use burn::prelude::*;
use burn_autodiff::Autodiff;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::NoCheckpointing;
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_tch::{LibTorch, LstmTape, lstm_forward, lstm_inference};

use std::cell::Cell;

type Tracked = Autodiff<LibTorch, NoCheckpointing>;

thread_local! {
    static SEQUENCES: Cell<usize> = const { Cell::new(0) };
}

/// How many sequences took ATen's LSTM on this thread: what the LibTorch backend test checks
/// the path by (tests run on threads of their own).
pub fn sequences() -> usize {
    SEQUENCES.get()
}

/// The inputs of one sequence: x [batch, seq, input], the packed weights w_ih [input, 4H] and
/// w_hh [H, 4H], and both biases [4H].
pub(crate) type LstmInputs = (Tensor<3>, Tensor<2>, Tensor<2>, Tensor<1>, Tensor<1>);

/// [batch, seq + 1, H] (the hidden states, then the final cell state) from the zero state,
/// where all five inputs are LibTorch tensors: under burn's autodiff as one op with its
/// backward, without it ATen's forward alone. The inputs back otherwise.
#[allow(clippy::result_large_err)]
pub(crate) fn sequence(inputs: LstmInputs) -> Result<Tensor<3>, LstmInputs> {
    let (x, wx, wh, bx, bh) = inputs;
    let devices = [
        x.device(),
        wx.device(),
        wh.device(),
        bx.device(),
        bh.device(),
    ];
    let on_libtorch = devices
        .iter()
        .all(|d| d.clone().inner() == Device::libtorch());
    let tracked = devices.iter().filter(|d| d.is_autodiff()).count();
    if !on_libtorch || (tracked != 0 && tracked != devices.len()) {
        return Err((x, wx, wh, bx, bh));
    }
    if tracked == 0 {
        return Ok(inference((x, wx, wh, bx, bh)));
    }
    // Another gradient-checkpointing strategy than the trainer's (none) is another backend
    // type: the cell then runs as elsewhere. (Clones: the conversion consumes its tensor.)
    let (Ok(xp), Ok(wxp), Ok(whp), Ok(bxp), Ok(bhp)) = (
        x.clone().try_into_primitive::<Tracked>(),
        wx.clone().try_into_primitive::<Tracked>(),
        wh.clone().try_into_primitive::<Tracked>(),
        bx.clone().try_into_primitive::<Tracked>(),
        bh.clone().try_into_primitive::<Tracked>(),
    ) else {
        return Err((x, wx, wh, bx, bh));
    };
    drop((x, wx, wh, bx, bh));
    let (x, wx, wh, bx, bh) = (xp, wxp, whp, bxp, bhp);
    let nodes = [x.node(), wx.node(), wh.node(), bx.node(), bh.node()];
    let out = match LstmBackward
        .prepare::<NoCheckpointing>(nodes)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let (value, tape) = lstm_forward(
                x.primitive(),
                wx.primitive(),
                wh.primitive(),
                bx.primitive(),
                bh.primitive(),
            );
            prep.finish(tape, value)
        }
        // Nothing asks for a gradient: ATen's forward alone, no graph.
        OpsKind::UnTracked(prep) => prep.finish(lstm_inference(
            x.primitive(),
            wx.primitive(),
            wh.primitive(),
            bx.primitive(),
            bh.primitive(),
        )),
    };
    SEQUENCES.set(SEQUENCES.get() + 1);
    Ok(Tensor::from_primitive::<Tracked>(out))
}

/// ATen's forward alone, on plain LibTorch tensors.
fn inference((x, wx, wh, bx, bh): LstmInputs) -> Tensor<3> {
    let x = x.try_into_primitive::<LibTorch>().expect("on LibTorch");
    let [wx, wh] = [wx, wh].map(|w| w.try_into_primitive::<LibTorch>().expect("on LibTorch"));
    let [bx, bh] = [bx, bh].map(|b| b.try_into_primitive::<LibTorch>().expect("on LibTorch"));
    SEQUENCES.set(SEQUENCES.get() + 1);
    Tensor::from_primitive::<LibTorch>(lstm_inference(&x, &wx, &wh, &bx, &bh))
}

/// Hands the output's gradient to the tape and each input's gradient to its node.
#[derive(Debug)]
struct LstmBackward;

impl Backward<LibTorch, 5> for LstmBackward {
    type State = LstmTape;

    fn backward(self, ops: Ops<LstmTape, 5>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = grads.consume::<LibTorch>(&ops.node);
        let input_grads = ops.state.backward(&grad);
        for (parent, g) in ops.parents.into_iter().zip(input_grads) {
            if let Some(node) = parent {
                grads.register::<LibTorch>(node.id, g);
            }
        }
    }
}

#!/usr/bin/env python3
"""Builds small CNN-LSTM policies as ONNX (random weights, fixed seeds) with their manifests, into
the policy registry: $MILES_MODELS/policies/test-compact/{1,2}/ (tests) and bench-compact/1/
(a realistically sized compact policy for `miles-perception bench`). The perception tests and
benchmarks run it; issue 4's trainer will write real ones in the same layout.

The network is the shape of the MILES policy at a small size: conv layers on the wrist RGB (64²),
an MLP on the 6-d wrench, concatenated into a one-step LSTM whose hidden state the caller carries,
and a tanh head giving 7 values in [-1, 1] (3 translation, 3 rotation vector, 1 gripper) that the
manifest's min/max constants de-normalise.
"""
import hashlib
import json
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = os.environ.get("MILES_MODELS", os.path.join(ROOT, ".cache", "models"))
H = 32


def build_bench(seed, hidden=256):
    """A compact policy of realistic size for benchmarks: 4 strided 3x3 convs (32-64-128-256) on
    64x64 RGB, a 100-d force MLP, LSTM(256), 7 outputs."""
    rng = np.random.default_rng(seed)
    w = lambda *shape, s=0.05: numpy_helper.from_array((rng.standard_normal(shape) * s).astype(np.float32))
    inits, nodes = [], []

    def init(name, arr):
        arr.name = name
        inits.append(arr)
        return name

    x, cin = "image", 3
    for i, cout in enumerate([32, 64, 128, 256]):
        nodes.append(helper.make_node("Conv", [x, init(f"w{i}", w(cout, cin, 3, 3)), init(f"b{i}", w(cout, s=0.01))],
                                      [f"c{i}"], strides=[2, 2], pads=[1, 1, 1, 1]))
        nodes.append(helper.make_node("Relu", [f"c{i}"], [f"r{i}"]))
        x, cin = f"r{i}", cout
    nodes += [
        helper.make_node("GlobalAveragePool", [x], ["gap"]),
        helper.make_node("Flatten", ["gap"], ["img_feat"], axis=1),
        helper.make_node("Gemm", ["wrench", init("fw", w(100, 6)), init("fb", w(100, s=0.01))], ["f1"], transB=1),
        helper.make_node("Relu", ["f1"], ["force_feat"]),
        helper.make_node("Concat", ["img_feat", "force_feat"], ["feat"], axis=1),
        helper.make_node("Unsqueeze", ["feat", init("axis0", numpy_helper.from_array(np.array([0], np.int64)))], ["x"]),
        helper.make_node("LSTM", ["x", init("W", w(1, 4 * hidden, 356)), init("R", w(1, 4 * hidden, hidden)),
                                  init("B", w(1, 8 * hidden, s=0.01)), "", "h_in", "c_in"],
                         ["y", "h_out", "c_out"], hidden_size=hidden),
        helper.make_node("Squeeze", ["h_out", "axis0"], ["h"]),
        helper.make_node("Gemm", ["h", init("hw", w(7, hidden)), init("hb", w(7, s=0.01))], ["head"], transB=1),
        helper.make_node("Tanh", ["head"], ["action"]),
    ]
    return graph_model(nodes, inits, hidden)


def graph_model(nodes, inits, hidden):
    graph = helper.make_graph(
        nodes, "compact_policy",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, 64, 64]),
         helper.make_tensor_value_info("wrench", TensorProto.FLOAT, ["batch", 6]),
         helper.make_tensor_value_info("h_in", TensorProto.FLOAT, [1, "batch", hidden]),
         helper.make_tensor_value_info("c_in", TensorProto.FLOAT, [1, "batch", hidden])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 7]),
         helper.make_tensor_value_info("h_out", TensorProto.FLOAT, [1, "batch", hidden]),
         helper.make_tensor_value_info("c_out", TensorProto.FLOAT, [1, "batch", hidden])],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="miles-test")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def build(seed):
    rng = np.random.default_rng(seed)
    w = lambda *shape, s=0.3: numpy_helper.from_array((rng.standard_normal(shape) * s).astype(np.float32))
    inits = []

    def init(name, arr):
        arr.name = name
        inits.append(arr)
        return name

    nodes = [
        helper.make_node("Conv", ["image", init("c1w", w(8, 3, 5, 5, s=0.1)), init("c1b", w(8, s=0.01))], ["c1"],
                         strides=[2, 2], pads=[2, 2, 2, 2]),
        helper.make_node("Relu", ["c1"], ["r1"]),
        helper.make_node("Conv", ["r1", init("c2w", w(16, 8, 3, 3, s=0.1)), init("c2b", w(16, s=0.01))], ["c2"],
                         strides=[2, 2], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c2"], ["r2"]),
        helper.make_node("GlobalAveragePool", ["r2"], ["gap"]),
        helper.make_node("Flatten", ["gap"], ["img_feat"], axis=1),
        helper.make_node("Gemm", ["wrench", init("fw", w(8, 6)), init("fb", w(8, s=0.01))], ["f1"], transB=1),
        helper.make_node("Relu", ["f1"], ["force_feat"]),
        helper.make_node("Concat", ["img_feat", "force_feat"], ["feat"], axis=1),
        helper.make_node("Unsqueeze", ["feat", init("axis0", numpy_helper.from_array(np.array([0], np.int64)))], ["x"]),
        helper.make_node("LSTM", ["x", init("W", w(1, 4 * H, 24, s=0.2)), init("R", w(1, 4 * H, H, s=0.2)),
                                  init("B", w(1, 8 * H, s=0.05)), "", "h_in", "c_in"],
                         ["y", "h_out", "c_out"], hidden_size=H),
        helper.make_node("Squeeze", ["h_out", "axis0"], ["h"]),
        helper.make_node("Gemm", ["h", init("hw", w(7, H)), init("hb", w(7, s=0.01))], ["head"], transB=1),
        helper.make_node("Tanh", ["head"], ["action"]),
    ]
    return graph_model(nodes, inits, H)


def write(version, seed, name="test-compact", model=None, hidden=H, description=None):
    d = os.path.join(MODELS, "policies", name, str(version))
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, "policy.onnx")
    data = (model or build(seed)).SerializeToString()
    with open(path, "wb") as f:
        f.write(data)
    manifest = {
        "name": name,
        "version": version,
        "kind": "policy",
        "description": description or "test policy: compact CNN + force MLP + LSTM(32), random weights",
        "file": "policy.onnx",
        "sha256": hashlib.sha256(data).hexdigest(),
        "image": {"input": "image", "size": 64, "resize": 64,
                  "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]},
        "wrench": {"input": "wrench", "mean": [0.0] * 6, "std": [10.0, 10.0, 10.0, 1.0, 1.0, 1.0]},
        "state": [{"input": "h_in", "output": "h_out", "shape": [1, 1, hidden]},
                  {"input": "c_in", "output": "c_out", "shape": [1, 1, hidden]}],
        "action": {"output": "action",
                   "min": [-0.01, -0.01, -0.01, -0.05, -0.05, -0.05, 0.0],
                   "max": [0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 1.0],
                   "gripper_threshold": 0.5},
    }
    with open(os.path.join(d, "policy.json"), "w") as f:
        json.dump(manifest, f, indent=2)
    print(f"policy {name} v{version}: {path}")


if __name__ == "__main__":
    write(1, seed=1)
    write(2, seed=2)
    write(1, seed=3, name="bench-compact", model=build_bench(3), hidden=256,
          description="benchmark policy: 4 strided convs (32-64-128-256) + 100-d force MLP + LSTM(256)")

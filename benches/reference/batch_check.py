"""Would batching disturbance checks into one ONNX Runtime run pay? The feature model as the
service runs it (input fixed at 1 x 3 x S x S) against the same file with a symbolic batch,
in ONNX Runtime's Python API with the service's options (all graph optimisations, N intra-op
threads): session.run per image at batch 1, 2 and 4, and how far an image's tokens move when
other images share its run (the int8 models quantise activations dynamically, with one scale
per tensor, so a batch's images change each other's result). Prints one line per round.

  "$(bash scripts/python-env.sh)" benches/reference/batch_check.py --manifest .cache/models/dino-int8-112-b8/manifest.json
"""

import argparse
import collections
import json
import os
import tempfile
import time

import numpy as np
import onnx
import onnxruntime as ort


def session(path, threads):
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = threads
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def with_symbolic_batch(path, out):
    """The same graph with its input's and outputs' first dim named `batch` (and the shapes
    recorded for intermediates dropped, so none keeps the batch of 1)."""
    m = onnx.load(path)
    for value in list(m.graph.input[:1]) + list(m.graph.output):
        dim = value.type.tensor_type.shape.dim[0]
        dim.ClearField("dim_value")
        dim.dim_param = "batch"
    del m.graph.value_info[:]
    onnx.save(m, out)


def p50_ms(s, name, x, runs):
    for _ in range(5):
        s.run(None, {name: x})
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        s.run(None, {name: x})
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--manifest", required=True, help="a miles patch-feature manifest.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    with open(a.manifest) as f:
        m = json.load(f)
    fixed_path = os.path.join(os.path.dirname(a.manifest), m["file"])
    size, name = m["input"]["size"], m["input"]["name"]
    with tempfile.TemporaryDirectory() as tmp:
        batched_path = os.path.join(tmp, "batch.onnx")
        with_symbolic_batch(fixed_path, batched_path)
        fixed, batched = session(fixed_path, a.threads), session(batched_path, a.threads)
        rng = np.random.default_rng(0)
        x = rng.standard_normal((4, 3, size, size)).astype(np.float32)
        prefix = m["output"]["prefix_tokens"]
        alone = fixed.run(None, {name: x[:1]})[0][0, prefix:]
        in_four = batched.run(None, {name: x})[0][0, prefix:]
        unit = lambda t: t / np.linalg.norm(t, axis=1, keepdims=True)  # noqa: E731
        print(json.dumps(dict(
            model=m["name"],
            batch1_max_abs_diff=float(np.abs(batched.run(None, {name: x[:1]})[0][0, prefix:] - alone).max()),
            batch4_max_abs_diff=float(np.abs(in_four - alone).max()),
            token_max_abs=float(np.abs(alone).max()),
            # the check's statistic between the image alone and the same image in a batch of 4
            batch4_mean_patch_cosine=float((unit(alone) * unit(in_four)).sum(1).mean()),
        )))
        for _ in range(a.rounds):
            row = {"fixed_b1_ms": p50_ms(fixed, name, x[:1], a.runs)}
            for b in (1, 2, 4):
                row[f"batched_b{b}_ms_per_image"] = p50_ms(batched, name, x[:b], a.runs) / b
            print(json.dumps({k: round(v, 2) for k, v in row.items()}))
        # Whether ONNX Runtime still folds the position-embedding resize (it needs every input
        # dim fixed): the optimised graphs' Resize and Shape nodes.
        for label, path in (("fixed", fixed_path), ("batched", batched_path)):
            opt = os.path.join(tmp, label + ".opt.onnx")
            so = ort.SessionOptions()
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
            so.optimized_model_filepath = opt
            ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
            ops = collections.Counter(n.op_type for n in onnx.load(opt).graph.node)
            print(json.dumps({"graph": label, "nodes": sum(ops.values()),
                              "Resize": ops.get("Resize", 0), "Shape": ops.get("Shape", 0)}))


if __name__ == "__main__":
    main()

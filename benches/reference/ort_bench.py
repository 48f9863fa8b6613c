"""The peer of `miles-perception bench`'s disturbance check: the same ONNX file in ONNX Runtime's own
Python API, with the same session options (all graph optimisations, N intra-op threads).

Times `session.run` on the image `miles-perception bench` sends (the same deterministic 224 x 224
RGB8 texture: a ViT's int8 kernels cost a few percent more on textured input than on noise), and
the check as a Python user would write it: the image resized to the model's S x S once (bilinear,
pixel centres, by torch's interpolate) and normalised, then per check run, the per-patch cosine
against a reference's tokens and their mean, whose value (`similarity`, the bench's two images) tells
whether the service preprocesses as torch does. Prints one JSON object on stdout.

  python benches/reference/ort_bench.py --manifest .cache/models/dino-int8-112-b8/manifest.json --threads 2

With --turns, it takes turns with `miles-perception bench --compare --turns K`: after its warm-up
it prints {"ready": true}, then for each line "N" on stdin runs N checks and prints
{"model_ms": [each session.run], "check_ms": [each whole check]}, until stdin closes.
"""

import argparse
import json
import os
import sys
import time

import numpy as np
import onnxruntime as ort


def percentile(xs, p):
    """The bench's percentile: the sorted sample at (n - 1) p rounded half up."""
    xs = sorted(xs)
    return xs[int((len(xs) - 1) * p + 0.5)]


def bench_image(size, seed):
    """`miles-perception bench`'s test image: an xorshift texture over a horizontal ramp."""
    x = (seed * 2654435761 + 1) & 0xFFFFFFFF
    data = np.empty(size * size * 3, np.uint8)
    for i in range(size * size * 3):
        x ^= (x << 13) & 0xFFFFFFFF
        x ^= x >> 17
        x ^= (x << 5) & 0xFFFFFFFF
        data[i] = (i // 3 % size + x % 64) % 256
    return data.reshape(size, size, 3)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--manifest", required=True, help="a miles patch-feature manifest.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=60)
    ap.add_argument("--turns", action="store_true",
                    help="take turns with `miles-perception bench --compare --turns K` over stdin/stdout")
    ap.add_argument("--profile", metavar="PREFIX",
                    help="ONNX Runtime's per-operator profile, written to PREFIX_<timestamp>.json")
    a = ap.parse_args()
    with open(a.manifest) as f:
        m = json.load(f)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = a.threads
    if a.profile:
        so.enable_profiling = True
        so.profile_file_prefix = a.profile
    path = os.path.join(os.path.dirname(a.manifest), m["file"])
    session = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    size, name, out = m["input"]["size"], m["input"]["name"], m["output"]["name"]
    prefix = m["output"]["prefix_tokens"]
    mean = np.array(m["input"]["mean"], np.float32).reshape(3, 1, 1)
    std = np.array(m["input"]["std"], np.float32).reshape(3, 1, 1)

    def tensor(rgb8):
        import torch  # the resize only; the peer's requirements bring it

        x = torch.from_numpy(rgb8).permute(2, 0, 1)[None].float() / 255.0
        x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
        return (x[0].numpy() - mean) / std

    def tokens(x):
        t = session.run([out], {name: x})[0][0, prefix:]
        return t / np.linalg.norm(t, axis=1, keepdims=True)

    # Resized once, outside the timed loop: torch's own thread pool would otherwise spin beside
    # ONNX Runtime's on the two cores.
    reference = tokens(tensor(bench_image(224, 1))[None])
    x = tensor(bench_image(224, 2))[None]
    for _ in range(3):
        session.run([out], {name: x})

    def runs(n):
        """n times: session.run alone, then the whole check in numpy; each in ms."""
        model_ms, check_ms, similarity = [], [], None
        for _ in range(n):
            t = time.perf_counter()
            session.run([out], {name: x})
            model_ms.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            similarity = float((tokens(x) * reference).sum(1).mean())
            check_ms.append((time.perf_counter() - t) * 1e3)
        return model_ms, check_ms, similarity

    if a.turns:
        print(json.dumps({"ready": True}), flush=True)
        for line in sys.stdin:
            model_ms, check_ms, _ = runs(int(line))
            print(json.dumps({"model_ms": model_ms, "check_ms": check_ms}), flush=True)
        return
    model_ms, check_ms, similarity = runs(a.runs)
    print(json.dumps(dict(
        framework=f"onnxruntime {ort.__version__} (Python)", model=m["name"], size=size, threads=a.threads,
        runs=a.runs, model_p50_ms=percentile(model_ms, 0.5), model_p99_ms=percentile(model_ms, 0.99),
        check_p50_ms=percentile(check_ms, 0.5), check_p99_ms=percentile(check_ms, 0.99),
        similarity=similarity, profile=session.end_profiling() if a.profile else None)))


if __name__ == "__main__":
    main()

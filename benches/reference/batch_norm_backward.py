"""Batch norm's backward pass two ways in LibTorch, per training step of the BC networks.

burn's default `batch_norm_train_backward` (the formula vendor/burn-tch used before it called
ATen's fused kernel) against `aten::native_batch_norm_backward` (what vendor/burn-tch's shim now
calls, and what PyTorch's autograd runs), on every batch norm's activation shape in one
`miles-trainer bench` step at 64 x 64 and 128 frames: the compact network's three (the first
one in the layout its patchify product leaves, channels outermost) and ResNet-18's twenty. The
two are alternated call by call in one process, so the host's drift moves both alike. Prints the
gradients' largest difference and each network's sum of per-shape medians, ms.

  python benches/reference/batch_norm_backward.py [--threads 2] [--runs 60]
"""

import argparse
import time

import torch

DIMS = [0, 2, 3]
PER_CHANNEL = (1, -1, 1, 1)


def formula(x, gamma, mean, var, eps, g):
    """burn's default: normalise, two sums, then the input gradient elementwise."""
    n = x.numel() / x.shape[1]
    invstd = (var + eps).rsqrt()
    normalized = (x - mean.view(PER_CHANNEL)) * invstd.view(PER_CHANNEL)
    beta = g.sum(DIMS)
    gamma_grad = (g * normalized).sum(DIMS)
    scale = (gamma * invstd).view(PER_CHANNEL)
    dx = scale * (g - (beta / n).view(PER_CHANNEL) - normalized * (gamma_grad / n).view(PER_CHANNEL))
    return dx, gamma_grad, beta


def fused(x, gamma, mean, var, eps, g):
    invstd = (var + eps).rsqrt()
    return torch.ops.aten.native_batch_norm_backward(g, x, gamma, None, None, mean, invstd, True, eps,
                                                     [True, True, True])


def shapes(network):
    """(N, C, H, W) of each batch norm's input, and whether it is channels-outermost."""
    if network == "compact":
        return [((128, 32, 16, 16), True), ((128, 64, 8, 8), False), ((128, 64, 4, 4), False)]
    layers = [((128, 64, 32, 32), False)] + [((128, 64, 16, 16), False)] * 4
    for c, s in ((128, 8), (256, 4), (512, 2)):
        layers += [((128, c, s, s), False)] * 5  # two blocks of two, and the downsampling shortcut
    return layers


def tensor(shape, channels_outermost):
    if channels_outermost:
        n, c, h, w = shape
        return torch.randn(c, n, h, w).transpose(0, 1)
    return torch.randn(shape)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=60)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    print(f"pytorch {torch.__version__}, {a.threads} threads, {a.runs} alternated runs per shape")
    for network in ("compact", "miles-resnet18"):
        total = {"formula": 0.0, "fused": 0.0}
        worst = 0.0
        for shape, outermost in shapes(network):
            x, g = tensor(shape, outermost), tensor(shape, outermost)
            gamma = torch.rand(shape[1]) + 0.5
            mean, var = x.mean(DIMS), x.var(DIMS, unbiased=False)
            args = (x, gamma, mean, var, 1e-5, g)
            worst = max(worst, max((p - q).abs().max().item() for p, q in zip(formula(*args), fused(*args))))
            times = {"formula": [], "fused": []}
            for _ in range(a.runs):
                for name, f in (("formula", formula), ("fused", fused)):
                    t = time.perf_counter()
                    f(*args)
                    times[name].append(time.perf_counter() - t)
            for name, ts in times.items():
                total[name] += sorted(ts)[len(ts) // 2] * 1e3
        print(f"{network:15s} batch norm backward per step: formula {total['formula']:.2f} ms, "
              f"fused {total['fused']:.2f} ms ({total['formula'] / total['fused']:.2f}x); "
              f"largest gradient difference {worst:.1e}")


if __name__ == "__main__":
    main()

"""The peer of `miles-trainer bench`: the same three networks and the same training step in PyTorch.

One step = the batch from host memory (a copy, as burn's step builds its tensors from the host
batch), forward, masked MSE (the BC policies) or the keypoint network's four-part loss (weights
1, 1, 0.3, 0.3 as the trainer's defaults), backward and an AdamW update (lr 1e-3 and burn's
defaults: weight decay 1e-4, eps 1e-5), on synthetic data of the shapes `miles-trainer bench` uses: 16
sequences x 8 frames at S x S for the BC policies, 32 frames at 64 x 64 with 16 keypoints for
Self-Replay's network. The LSTM is `torch.nn.LSTM`, what a PyTorch user would write.

Prints one JSON object per network on stdout (the BC policies with their step's parts in seconds,
"phases": {"upload", "forward", "backward", "optimizer"}):
  {"network": "compact", "image_size": 64, "batch": 16, "seq": 8, "frames_per_s": ..., ...}

  python benches/reference/torch_bench.py --image-size 64 --steps 6 --threads 2

With --device cuda (the GPU check, scripts/gpu-bench.sh), the networks and the optimizer's state
live on the GPU, each step uploads its batch from host memory, and every timed step ends with
torch.cuda.synchronize().

With --turns (one BC network), it takes turns with `miles-trainer bench --compare --turns K`:
after a warm-up step it prints {"ready": true}, then for each line "N" on stdin runs N steps and
prints {"seconds": [each step's wall seconds], "phases": {the parts, summed over the N}}, until
stdin closes.
"""

import argparse
import json
import sys
import time

import torch
from torch import nn
import torch.nn.functional as F

DEVICE = torch.device("cpu")


def sync():
    """The step's kernels finished (a GPU runs them asynchronously; on the CPU a no-op)."""
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()


def conv_bn(cin, cout, k, stride, pad):
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, pad, bias=False), nn.BatchNorm2d(cout))


class CompactCnn(nn.Module):
    """A 4x4/4 patchify stem, two 3x3/2 convs, 2x2 average pooling, a linear layer."""

    def __init__(self, out):
        super().__init__()
        spec = [(3, 32, 4, 4, 0), (32, 64, 3, 2, 1), (64, 64, 3, 2, 1)]
        self.layers = nn.ModuleList(conv_bn(*s) for s in spec)
        self.fc = nn.Linear(64 * 4, out)

    def forward(self, x):
        for layer in self.layers:
            x = F.relu(layer(x))
        x = F.adaptive_avg_pool2d(x, 2).flatten(1)
        return F.relu(self.fc(x))


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.a = conv_bn(cin, cout, 3, stride, 1)
        self.b = conv_bn(cout, cout, 3, 1, 1)
        self.down = conv_bn(cin, cout, 1, stride, 0) if stride != 1 or cin != cout else None

    def forward(self, x):
        shortcut = self.down(x) if self.down is not None else x
        return F.relu(self.b(F.relu(self.a(x))) + shortcut)


class ResNet18(nn.Module):
    """torchvision's ResNet-18 layout with its 1000-d output layer."""

    def __init__(self, out):
        super().__init__()
        self.stem = conv_bn(3, 64, 7, 2, 3)
        blocks, cin = [], 64
        for i, cout in enumerate([64, 128, 256, 512]):
            blocks += [BasicBlock(cin, cout, 1 if i == 0 else 2), BasicBlock(cout, cout, 1)]
            cin = cout
        self.blocks = nn.Sequential(*blocks)
        self.fc = nn.Linear(512, out)

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.stem(x)), 3, 2, 1)
        x = self.blocks(x).mean(dim=(2, 3))
        return F.relu(self.fc(x))


class BcPolicy(nn.Module):
    """Image encoder + force MLP -> LSTM -> translation, rotation, gripper (7 outputs)."""

    def __init__(self, architecture):
        super().__init__()
        feat, hidden = (128, 128) if architecture == "compact" else (1000, 1000)
        self.encoder = CompactCnn(feat) if architecture == "compact" else ResNet18(feat)
        self.wrench = nn.Sequential(nn.Linear(6, 64), nn.ReLU(), nn.Linear(64, 100), nn.ReLU())
        self.lstm = nn.LSTM(feat + 100, hidden, batch_first=True)
        self.translation = nn.Linear(hidden, 3)
        self.rotation = nn.Linear(hidden, 3)
        self.gripper = nn.Linear(hidden, 1)

    def forward(self, images, wrench):
        b, t = images.shape[:2]
        img = self.encoder(images.flatten(0, 1))
        wr = self.wrench(wrench.flatten(0, 1))
        hs, _ = self.lstm(torch.cat([img, wr], 1).view(b, t, -1))
        hs = hs.flatten(0, 1)
        out = torch.cat([self.translation(hs), self.rotation(hs), self.gripper(hs)], 1)
        return out.view(b, t, 7)


class Dsae(nn.Module):
    """Self-Replay's deep spatial autoencoder with shared action, stage and reached heads."""

    def __init__(self, keypoints=16, stages=2, recon=16):
        super().__init__()
        self.c1 = conv_bn(3, 32, 4, 2, 1)
        self.c2 = conv_bn(32, 32, 3, 2, 1)
        self.c3 = nn.Conv2d(32, keypoints, 3, 1, 1)
        self.decoder = nn.Linear(2 * keypoints, recon * recon)
        def head(n):
            return nn.Sequential(nn.Linear(2 * keypoints, 64), nn.ReLU(), nn.Linear(64, n))

        self.action, self.stage, self.reached = head(7), head(stages), head(1)

    def forward(self, x):
        f = self.c3(F.relu(self.c2(F.relu(self.c1(x)))))
        b, k, h, w = f.shape
        p = F.softmax(f.view(b, k, h * w), 2)
        gx = torch.linspace(-1 + 1 / w, 1 - 1 / w, w)
        gy = torch.linspace(-1 + 1 / h, 1 - 1 / h, h)
        coords = torch.stack([gx.repeat(h), gy.repeat_interleave(w)], 1)  # [hw, 2]
        kp = (p @ coords).transpose(1, 2).reshape(b, 2 * k)
        return self.decoder(kp), self.action(kp), self.stage(kp), self.reached(kp)


ADAMW_FUSED = False  # --adamw fused: one ATen kernel for all parameters (PyTorch's CPU default is a loop)


def adamw(model):
    """burn's AdamWConfig::new() with the bench's learning rate."""
    return torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.999), eps=1e-5, weight_decay=1e-4,
                             fused=ADAMW_FUSED)


def seconds_per_step(step, steps):
    step()  # warm-up: allocations, kernel selection
    t0 = time.perf_counter()
    for _ in range(max(steps, 1)):
        step()
    return (time.perf_counter() - t0) / max(steps, 1)


def serve_turns(step, phases):
    """--turns: the steps each stdin line asks for, each one timed, and the turn's step parts
    summed (`phases`, which `step` adds to)."""
    step()  # warm-up, as seconds_per_step's
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        seconds, before = [], dict(phases)
        for _ in range(int(line)):
            t0 = time.perf_counter()
            step()
            seconds.append(time.perf_counter() - t0)
        parts = {k: phases[k] - before[k] for k in phases}
        print(json.dumps({"seconds": seconds, "phases": parts}), flush=True)


def bench_policy(architecture, size, steps, turns=False):
    b, t = 16, 8
    model = BcPolicy(architecture).train().to(DEVICE)
    optim = adamw(model)
    host = [torch.randn(b, t, 3, size, size), torch.randn(b, t, 6), torch.rand(b, t, 7) * 2 - 1, torch.ones(b, t)]
    phases = dict(upload=0.0, forward=0.0, backward=0.0, optimizer=0.0)
    timed = [0]

    def step():
        t0 = time.perf_counter()
        # The batch from host memory, as burn's step builds its tensors from the host batch.
        images, wrench, action, mask = (x.clone() if DEVICE.type == "cpu" else x.to(DEVICE) for x in host)
        t1 = time.perf_counter()
        optim.zero_grad(set_to_none=True)
        err = (model(images, wrench) - action).square() * mask.unsqueeze(2)
        loss = err.sum() / (mask.sum().clamp(min=1) * 7)
        loss.item()  # burn's step reads the loss back before the backward pass
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        optim.step()
        sync()
        t4 = time.perf_counter()
        if timed[0] > 0:  # the warm-up step is not counted
            for k, d in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                phases[k] += d
        timed[0] += 1

    if turns:
        return serve_turns(step, phases)
    dt = seconds_per_step(step, steps)
    return dict(network=architecture, image_size=size, batch=b, seq=t, frames=b * t, seconds_per_step=dt,
                frames_per_s=b * t / dt, parameters=sum(p.numel() for p in model.parameters()),
                phases={k: v / max(steps, 1) for k, v in phases.items()})


def bench_dsae(steps):
    b, size, k = 32, 64, 16
    model = Dsae(keypoints=k).train().to(DEVICE)
    optim = adamw(model)
    images = (torch.rand(b, 3, size, size) * 4 - 2).to(DEVICE)
    target = torch.rand(b, 16 * 16).to(DEVICE)
    action = torch.full((b, 7), 0.1).to(DEVICE)
    stage = (torch.arange(b) % 2).to(DEVICE)
    reached = (torch.arange(b) % 5 == 0).float().unsqueeze(1).to(DEVICE)
    pos_weight = torch.tensor(4.0).to(DEVICE)

    def step():
        optim.zero_grad(set_to_none=True)
        recon, act, stage_logits, reached_logit = model(images)
        loss = (F.mse_loss(recon, target) + F.mse_loss(act, action) + 0.3 * F.cross_entropy(stage_logits, stage)
                + 0.3 * F.binary_cross_entropy_with_logits(reached_logit, reached, pos_weight=pos_weight))
        loss.backward()
        optim.step()
        sync()

    dt = seconds_per_step(step, steps)
    return dict(network="self-replay-dsae", image_size=size, batch=b, seq=1, frames=b, seconds_per_step=dt,
                frames_per_s=b / dt, parameters=sum(p.numel() for p in model.parameters()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--threads", type=int, default=0, help="intra-op threads (0: PyTorch's default)")
    ap.add_argument("--network", action="append", choices=["compact", "miles-resnet18", "self-replay-dsae"],
                    help="repeatable; all three when absent")
    ap.add_argument("--adamw", choices=["for-loop", "fused"], default="for-loop",
                    help="PyTorch's CPU default (a loop of tensor ops per parameter), or fused=True")
    ap.add_argument("--device", default="cpu", help="cpu, or cuda for the GPU check")
    ap.add_argument("--turns", action="store_true",
                    help="take turns with miles-trainer bench (one BC network): see above")
    a = ap.parse_args()
    global ADAMW_FUSED, DEVICE
    ADAMW_FUSED = a.adamw == "fused"
    DEVICE = torch.device(a.device)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.turns:
        if a.network is None or len(a.network) != 1 or a.network[0] == "self-replay-dsae":
            ap.error("--turns takes one --network, compact or miles-resnet18")
        return bench_policy(a.network[0], a.image_size, 0, turns=True)
    for net in a.network or ["compact", "miles-resnet18", "self-replay-dsae"]:
        r = bench_dsae(a.steps) if net == "self-replay-dsae" else bench_policy(net, a.image_size, a.steps)
        r.update(framework=f"pytorch {torch.__version__}" + (", fused AdamW" if ADAMW_FUSED else ""), threads=torch.get_num_threads(),
                 device=torch.cuda.get_device_name() if DEVICE.type == "cuda" else "cpu")
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()

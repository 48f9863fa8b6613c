"""`python -m miles_bridge.bench [--task lift] [--n 30]`: the bridge's timings over loopback gRPC.

Reset, Capture at each size (with and without depth), the control loop a policy runs
(ApplyAction with the next 64² observation, per step), and a 10 cm MoveTo; p50 / p90 in ms,
and the loop's rate against the contract's 10 Hz.
"""

import argparse
import time

import grpc
import numpy as np
from miles.v1 import (
    robot_control_pb2 as rc,
    robot_control_pb2_grpc as rc_grpc,
    sim_control_pb2 as sc,
    sim_control_pb2_grpc as sc_grpc,
    types_pb2 as ty,
)

from . import tasks
from .server import Bridge, serve


def timed(fn, n: int) -> tuple[float, float]:
    ms = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t) * 1000)
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 90))


def main() -> None:
    ap = argparse.ArgumentParser(prog="miles_bridge.bench", description=__doc__)
    ap.add_argument("--task", default="lift")
    ap.add_argument("--n", type=int, default=30)
    args = ap.parse_args()
    bridge = Bridge(tasks.builtin(), args.task, 0)
    server, port = serve(bridge, "127.0.0.1:0")
    ch = grpc.insecure_channel(f"127.0.0.1:{port}")
    robot, sim = rc_grpc.RobotControlStub(ch), sc_grpc.SimControlStub(ch)
    rows = []
    seeds = iter(range(11000, 11000 + 10 * args.n))
    reset = lambda: sim.Reset(sc.ResetRequest(task=args.task, seed=next(seeds)))  # noqa: E731
    rows.append(("Reset", *timed(reset, 5)))
    for size in (64, 128, 224):
        for depth in (False, True):
            req = rc.CaptureRequest(image=ty.ImageRequest(size=size), depth=depth)
            name = f"Capture {size}²{' + depth' if depth else ''}"
            rows.append((name, *timed(lambda: robot.Capture(req), args.n)))
    sim.Reset(sc.ResetRequest(task=args.task, seed=11000))
    step = rc.ApplyActionRequest(
        delta=ty.Pose(position=ty.Vec3(x=0.002), orientation=ty.Quaternion(w=1.0)),
        observe=ty.ImageRequest(size=64),
    )
    loop = timed(lambda: robot.ApplyAction(step), args.n)
    rows.append(("ApplyAction + 64² observation (one 0.1 s period)", *loop))
    here = robot.GetState(rc.GetStateRequest()).ee_pose
    offsets = iter([0.1, 0.0] * args.n)

    def move():  # 10 cm along y and back, alternately
        p = here.position
        target = ty.Pose(
            position=ty.Vec3(x=p.x, y=p.y + next(offsets), z=p.z), orientation=here.orientation
        )
        robot.MoveTo(rc.MoveToRequest(target=target))

    rows.append(("MoveTo 10 cm (to settled)", *timed(move, 4)))
    print(f"miles-robosuite-bridge bench, task {args.task}, {args.n} calls each (p50 / p90 ms)")
    for name, p50, p90 in rows:
        print(f"  {name:<52} {p50:8.1f} {p90:8.1f}")
    print(f"  control loop: {1000 / loop[0]:.1f} Hz at p50 (the contract's period is 10 Hz; "
          f"{'faster' if loop[0] < 100 else 'slower'} than real time)")
    ch.close()
    server.stop(grace=None)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""A miles RobotControl / SimControl client in Python, on stubs generated from proto/.

Connects, waits for the server's health check, reads the robot's state, captures a wrist image and
saves it as PNG. With --demo it also resets a task, runs the scripted demonstrator (streaming the
recorded frames) and reports the ground-truth outcome.

    python3 examples/python/client.py --addr 127.0.0.1:50051 --out out/
    python3 examples/python/client.py --addr 127.0.0.1:50051 --demo --task key_insert_twist --seed 3
"""
import argparse
import json
import os
import time

import grpc
import miles  # pip install clients/python (scripts/python-env.sh does)
from miles.v1 import sim_control_pb2 as sc, types_pb2 as t

MAX_MSG = 32 * 1024 * 1024


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--out", default="out")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--demo", action="store_true", help="reset a task and run its demonstrator")
    ap.add_argument("--task", default="usb_insertion")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    opts = [("grpc.max_receive_message_length", MAX_MSG)]
    with miles.channel(args.addr, options=opts) as channel:
        robot = miles.Robot(channel)
        robot.wait_healthy()

        info = robot.info()
        state = robot.state()
        p, q = state.ee_pose.position, state.ee_pose.orientation
        print(f"robot: {info.name}")
        print(f"ee position  [m]: ({p.x:.4f}, {p.y:.4f}, {p.z:.4f})")
        print(f"ee quaternion   : (w={q.w:.4f}, x={q.x:.4f}, y={q.y:.4f}, z={q.z:.4f})")
        print(f"gripper width [m]: {state.gripper_width:.4f}")

        t0 = time.perf_counter()
        obs = robot.capture(size=args.size)
        dt_ms = (time.perf_counter() - t0) * 1e3
        img = obs.wrist_rgb
        path = os.path.join(args.out, "wrist.png")
        with open(path, "wb") as f:
            f.write(img.data)
        print(f"captured {img.width}x{img.height} PNG ({len(img.data)} bytes) in {dt_ms:.1f} ms -> {path}")

        # Bad input is answered with INVALID_ARGUMENT and a message that says what to fix.
        try:
            bad = t.Pose(position=state.ee_pose.position, orientation=t.Quaternion(w=1.0, x=1.0))
            robot.move_to(bad)
            raise SystemExit("a non-unit quaternion was accepted")
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e
            print(f"bad quaternion -> {e.code().name}: {e.details()}")

        summary = {"capture_ms": dt_ms, "image": [img.width, img.height], "png_bytes": len(img.data)}
        if args.demo:
            reset = robot.reset(args.task, args.seed)
            print(f"task {reset.task.name}: {reset.task.description}")
            frames, starts = 0, []
            t0 = time.perf_counter()
            for frame in robot.demonstrate(record_hz=10, size=64):
                if frame.stage_start:
                    starts.append(frames)
                frames += 1
            wall = time.perf_counter() - t0
            gt = robot.ground_truth()
            overview = robot.sim.RenderOverview(sc.RenderOverviewRequest(width=640, height=480))
            with open(os.path.join(args.out, "overview.png"), "wb") as f:
                f.write(overview.data)
            print(f"demonstration: {frames} frames at 10 Hz, stages start at frames {starts}, {wall:.2f} s wall")
            print(f"ground truth: success={gt.success} progress={gt.progress:.2f} disturbed={gt.disturbed}")
            summary.update(task=args.task, seed=args.seed, frames=frames, success=gt.success, disturbed=gt.disturbed)
            if not gt.success:
                print(json.dumps(summary))
                raise SystemExit("the demonstrator did not solve the task")
        print(json.dumps(summary))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""MILES' disturbance check from Python: capture a reference from the robot, cache its DINO
features in the perception service, then compare later captures against it.

    python3 examples/python/perception_client.py --robot 127.0.0.1:50051 --perception 127.0.0.1:50052
"""
import argparse

import grpc
import miles  # pip install clients/python (scripts/python-env.sh does)

MAX_MSG = 32 * 1024 * 1024


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="127.0.0.1:50051")
    ap.add_argument("--perception", default="127.0.0.1:50052")
    args = ap.parse_args()
    opts = [("grpc.max_receive_message_length", MAX_MSG), ("grpc.max_send_message_length", MAX_MSG)]
    with miles.channel(args.robot, options=opts) as rch, \
            miles.channel(args.perception, options=opts) as pch:
        robot = miles.Robot(rch)
        robot.wait_healthy()
        perception = miles.Perception(pch)
        info = perception.info()
        fm = info.feature_model
        print(f"feature model: {fm.name} ({fm.patches} patches x {fm.dim})")

        ref = robot.capture(size=224).wrist_rgb
        r = perception.set_reference("waypoint-0", ref)
        print(f"reference cached: {r.patches} patches in {r.elapsed_ms:.0f} ms")

        # Move a little and come back: the scene is unchanged, so no disturbance.
        state = robot.state()
        p, q = state.ee_pose.position, state.ee_pose.orientation
        robot.move_to(miles.pose(p.x + 0.02, p.y, p.z, q.w, q.x, q.y, q.z))
        back = robot.move_to(state.ee_pose)
        live = robot.capture(size=224).wrist_rgb
        c = perception.check_disturbance("waypoint-0", live)
        print(f"after returning (settled={back.settled}): sim={c.mean_similarity:.3f} "
              f"p05={c.p05_similarity:.3f} disturbed={c.disturbed} ({c.elapsed_ms:.0f} ms)")
        if c.disturbed:
            raise SystemExit("an undisturbed scene was reported as disturbed")

        try:
            perception.check_disturbance("nope", live)
            raise SystemExit("an unknown reference was accepted")
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.NOT_FOUND, e
            print(f"unknown reference -> {e.code().name}: {e.details()}")


if __name__ == "__main__":
    main()

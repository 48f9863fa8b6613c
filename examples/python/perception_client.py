#!/usr/bin/env python3
"""MILES' disturbance check from Python: capture a reference from the robot, cache its DINO
features in the perception service, then compare later captures against it.

    python3 examples/python/perception_client.py --robot 127.0.0.1:50051 --perception 127.0.0.1:50052
"""
import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)  # generated stubs live in examples/python/miles/v1/

import grpc  # noqa: E402
from miles import connect  # noqa: E402

from miles.v1 import (  # noqa: E402
    perception_pb2 as pp,
    perception_pb2_grpc as pp_grpc,
    robot_control_pb2 as rc,
    robot_control_pb2_grpc as rc_grpc,
    types_pb2 as t,
)
from client import MAX_MSG, wait_healthy  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="127.0.0.1:50051")
    ap.add_argument("--perception", default="127.0.0.1:50052")
    args = ap.parse_args()
    opts = [("grpc.max_receive_message_length", MAX_MSG), ("grpc.max_send_message_length", MAX_MSG)]
    with connect.channel(args.robot, options=opts) as rch, \
            connect.channel(args.perception, options=opts) as pch:
        wait_healthy(rch)
        robot = rc_grpc.RobotControlStub(rch)
        perception = pp_grpc.PerceptionStub(pch)
        info = perception.GetPerceptionInfo(pp.GetPerceptionInfoRequest(), wait_for_ready=True, timeout=60)
        fm = info.feature_model
        print(f"feature model: {fm.name} ({fm.patches} patches x {fm.dim})")

        img = t.ImageRequest(size=224, encoding=t.IMAGE_ENCODING_PNG)
        ref = robot.Capture(rc.CaptureRequest(image=img)).wrist_rgb
        r = perception.SetReference(pp.SetReferenceRequest(id="waypoint-0", image=ref))
        print(f"reference cached: {r.patches} patches in {r.elapsed_ms:.0f} ms")

        # Move a little and come back: the scene is unchanged, so no disturbance.
        state = robot.GetState(rc.GetStateRequest())
        away = t.Pose(position=t.Vec3(x=state.ee_pose.position.x + 0.02, y=state.ee_pose.position.y,
                                      z=state.ee_pose.position.z), orientation=state.ee_pose.orientation)
        robot.MoveTo(rc.MoveToRequest(target=away))
        back = robot.MoveTo(rc.MoveToRequest(target=state.ee_pose))
        live = robot.Capture(rc.CaptureRequest(image=img)).wrist_rgb
        c = perception.CheckDisturbance(pp.CheckDisturbanceRequest(reference_id="waypoint-0", image=live))
        print(f"after returning (settled={back.settled}): sim={c.mean_similarity:.3f} "
              f"p05={c.p05_similarity:.3f} disturbed={c.disturbed} ({c.elapsed_ms:.0f} ms)")
        if c.disturbed:
            raise SystemExit("an undisturbed scene was reported as disturbed")

        try:
            perception.CheckDisturbance(pp.CheckDisturbanceRequest(reference_id="nope", image=live))
            raise SystemExit("an unknown reference was accepted")
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.NOT_FOUND, e
            print(f"unknown reference -> {e.code().name}: {e.details()}")


if __name__ == "__main__":
    main()

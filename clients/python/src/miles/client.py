"""A small typed API over the generated stubs: the calls a script needs most, with the
contract's messages in and out (nothing is hidden or converted behind the caller's back)."""

from __future__ import annotations

import json
import time
from typing import Any, Iterator

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from .v1 import (
    orchestrator_pb2 as op,
    orchestrator_pb2_grpc as op_grpc,
    perception_pb2 as pp,
    perception_pb2_grpc as pp_grpc,
    robot_control_pb2 as rc,
    robot_control_pb2_grpc as rc_grpc,
    sim_control_pb2 as sc,
    sim_control_pb2_grpc as sc_grpc,
    types_pb2 as ty,
)

_ENCODINGS = {"png": ty.IMAGE_ENCODING_PNG, "rgb8": ty.IMAGE_ENCODING_RGB8}
_GRIPPER = {
    None: ty.GRIPPER_COMMAND_UNSPECIFIED,
    "open": ty.GRIPPER_COMMAND_OPEN,
    "close": ty.GRIPPER_COMMAND_CLOSE,
}


def wait_healthy(channel: grpc.Channel, service: str = "", timeout_s: float = 30.0) -> None:
    """Blocks until the server's gRPC health check says SERVING for `service` ("" = the
    server); TimeoutError after `timeout_s`."""
    stub = health_pb2_grpc.HealthStub(channel)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=2)
            if reply.status == health_pb2.HealthCheckResponse.SERVING:
                return
        except grpc.RpcError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"{service or 'the server'} was not SERVING within {timeout_s} s")
        time.sleep(0.2)


def pose(x: float, y: float, z: float, qw: float = 1.0, qx: float = 0.0, qy: float = 0.0,
         qz: float = 0.0) -> ty.Pose:
    """A contract Pose (metres, unit quaternion w, x, y, z) in the robot's base frame."""
    return ty.Pose(position=ty.Vec3(x=x, y=y, z=z), orientation=ty.Quaternion(w=qw, x=qx, y=qy, z=qz))


class Robot:
    """miles.v1.RobotControl and, where the server has it, SimControl (miles-sim, the robosuite
    bridge) on one channel."""

    def __init__(self, channel: grpc.Channel):
        self.channel = channel
        self.control = rc_grpc.RobotControlStub(channel)
        self.sim = sc_grpc.SimControlStub(channel)

    def wait_healthy(self, timeout_s: float = 30.0) -> None:
        wait_healthy(self.channel, "miles.v1.RobotControl", timeout_s)

    def info(self) -> rc.RobotInfo:
        return self.control.GetInfo(rc.GetInfoRequest())

    def state(self) -> ty.RobotState:
        return self.control.GetState(rc.GetStateRequest())

    def capture(self, size: int = 128, encoding: str = "png", depth: bool = False
                ) -> ty.Observation:
        """The wrist camera (`size`² pixels, PNG or raw RGB8), the wrench and the state."""
        image = ty.ImageRequest(size=size, encoding=_ENCODINGS[encoding])
        return self.control.Capture(rc.CaptureRequest(image=image, depth=depth))

    def move_to(self, target: ty.Pose, gripper: str | None = None, max_linear_speed: float = 0.0,
                timeout_s: float = 0.0) -> rc.MoveToResponse:
        """Moves to `target` and returns how the motion ended (settled, stalled, force limit, …);
        0 means the robot's default for a limit."""
        return self.control.MoveTo(rc.MoveToRequest(
            target=target, gripper=_GRIPPER[gripper], max_linear_speed=max_linear_speed,
            timeout_s=timeout_s))

    def act(self, delta: ty.Pose, gripper: str | None = None) -> rc.ApplyActionResponse:
        """One relative action in the end-effector frame for one control period."""
        return self.control.ApplyAction(rc.ApplyActionRequest(delta=delta, gripper=_GRIPPER[gripper]))

    def reset(self, task: str, seed: int = 0) -> sc.ResetResponse:
        return self.sim.Reset(sc.ResetRequest(task=task, seed=seed))

    def demonstrate(self, record_hz: float = 10.0, size: int = 64) -> Iterator[sc.DemonstrationFrame]:
        """The scripted demonstrator's frames as it runs (simulators only)."""
        image = ty.ImageRequest(size=size, encoding=ty.IMAGE_ENCODING_RGB8)
        return self.sim.RunDemonstrator(sc.RunDemonstratorRequest(record_hz=record_hz, image=image))

    def ground_truth(self) -> sc.GroundTruth:
        return self.sim.GetGroundTruth(sc.GetGroundTruthRequest())


class Perception:
    """miles.v1.Perception: DINO disturbance checks and policies on ONNX Runtime."""

    def __init__(self, channel: grpc.Channel):
        self.channel = channel
        self.stub = pp_grpc.PerceptionStub(channel)

    def info(self, timeout_s: float = 60.0) -> pp.PerceptionInfo:
        return self.stub.GetPerceptionInfo(pp.GetPerceptionInfoRequest(), wait_for_ready=True,
                                           timeout=timeout_s)

    def set_reference(self, reference_id: str, image: ty.Image) -> pp.SetReferenceResponse:
        return self.stub.SetReference(pp.SetReferenceRequest(id=reference_id, image=image))

    def check_disturbance(self, reference_id: str, image: ty.Image) -> pp.DisturbanceCheck:
        return self.stub.CheckDisturbance(pp.CheckDisturbanceRequest(reference_id=reference_id,
                                                                     image=image))


class JobFailed(RuntimeError):
    """A job ended in a state other than SUCCEEDED; `job` is its final record."""

    def __init__(self, job: op.Job):
        super().__init__(f"job {job.id} ended {op.JobState.Name(job.state)}: {job.error}")
        self.job = job


class Orchestrator:
    """miles.v1.Orchestrator: start, watch and read jobs (demo, collect, train, evaluate,
    pipeline, calibrate, self-replay, multi-demo, multi-stage)."""

    def __init__(self, channel: grpc.Channel):
        self.channel = channel
        self.stub = op_grpc.OrchestratorStub(channel)

    def wait_healthy(self, timeout_s: float = 30.0) -> None:
        wait_healthy(self.channel, "miles.v1.Orchestrator", timeout_s)

    def start(self, kind: str, task: str = "", run: str = "",
              config: dict[str, Any] | None = None) -> op.Job:
        """Starts a job; `kind` as the CLI names it ("demo", "pipeline", "self-replay", …),
        `config` overrides merged over the daemon's defaults."""
        enum = "JOB_KIND_" + kind.upper().replace("-", "_")
        if not hasattr(op, enum):
            raise ValueError(f"unknown job kind {kind!r}")
        return self.stub.StartJob(op.StartJobRequest(
            kind=getattr(op, enum), task=task, run=run, config_json=json.dumps(config or {})))

    def watch(self, job_id: str) -> Iterator[op.JobEvent]:
        """The job's progress events from its first, until it ends."""
        return self.stub.WatchJob(op.WatchJobRequest(id=job_id))

    def get(self, job_id: str) -> op.Job:
        return self.stub.GetJob(op.GetJobRequest(id=job_id))

    def list(self) -> list[op.Job]:
        return list(self.stub.ListJobs(op.ListJobsRequest()).jobs)

    def cancel(self, job_id: str) -> op.Job:
        return self.stub.CancelJob(op.CancelJobRequest(id=job_id))

    def result(self, job_id: str) -> Any:
        """The finished job's result (parsed JSON); JobFailed unless it succeeded."""
        job = self.get(job_id)
        if job.state != op.JOB_STATE_SUCCEEDED:
            raise JobFailed(job)
        return json.loads(job.result_json or "null")

"""miles.v1 RobotControl + SimControl over robosuite, with health and reflection, on one port.

Every call that touches the simulation runs on one thread (`worker.Worker`: MuJoCo's renderer
is bound to the thread that made it); a motion (MoveTo, ApplyAction, RunDemonstrator, Reset) also
holds `Bridge.motion_lock`, taken without waiting, so a second one is refused with
FAILED_PRECONDITION while reads are answered between the motion's control steps.
Validation and status codes follow miles-sim's: bad input is INVALID_ARGUMENT naming the field.
"""

from __future__ import annotations

import io
import queue
import logging
import threading
import time
import uuid
from concurrent import futures
from contextlib import contextmanager

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from PIL import Image as PilImage
from scipy.spatial.transform import Rotation

from miles.v1 import (
    robot_control_pb2 as rc,
    robot_control_pb2_grpc as rc_grpc,
    sim_control_pb2 as sc,
    sim_control_pb2_grpc as sc_grpc,
    types_pb2 as ty,
)

from . import arm as A
from .frames import InvalidPose, Pose, pose_from_wire, quaternion_to_wire
from .lease import LEASE_METADATA, LeaseHeld, LeaseInvalid, Leases
from .security import Security, TokenInterceptor
from .tasks import Grip, Move, Stage, TaskSpec
from .worker import Worker

log = logging.getLogger("miles_bridge")

OUTCOMES = {
    "settled": rc.MOTION_OUTCOME_SETTLED,
    "stalled": rc.MOTION_OUTCOME_STALLED,
    "timeout": rc.MOTION_OUTCOME_TIMEOUT,
    "force_limit": rc.MOTION_OUTCOME_FORCE_LIMIT,
    "workspace_limit": rc.MOTION_OUTCOME_WORKSPACE_LIMIT,
    "stopped": rc.MOTION_OUTCOME_STOPPED,
    "period_elapsed": rc.MOTION_OUTCOME_PERIOD_ELAPSED,
}
GRIPPER = {ty.GRIPPER_COMMAND_OPEN: "open", ty.GRIPPER_COMMAND_CLOSE: "close"}
GRIPPER_PB = {"open": ty.GRIPPER_COMMAND_OPEN, "close": ty.GRIPPER_COMMAND_CLOSE}
# Variation fields robosuite's scenes cannot honour here: robosuite's own samplers place the
# objects and it has no distractors. (The grasp fields apply only to tasks that start with a
# tool in the hand, which none of robosuite's does, so they change nothing, as in miles-sim.)
UNSUPPORTED_VARIATION = (
    "distractors",
    "placement_position_m",
    "placement_yaw_rad",
    "distractors_in_view",
)


class Refused(Exception):
    """A request refused with a gRPC status code and message."""

    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


def invalid(message: str) -> Refused:
    return Refused(grpc.StatusCode.INVALID_ARGUMENT, message)


class Bridge:
    """The one robosuite arm this server drives, its current task and scene."""

    def __init__(
        self, tasks: list[TaskSpec], task: str, seed: int = 0, kp: float = A.DEFAULT_KP
    ):
        self.tasks = {t.name: t for t in tasks}
        self.kp = kp
        if task not in self.tasks:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(self.tasks)}")
        self.arms: dict[str, A.Arm] = {}
        self.worker = Worker()
        self.motion_lock = threading.Lock()
        self.leases = Leases()
        self.boot_id = uuid.uuid4().hex
        self.variation = sc.Variation()
        self.noise_rng = np.random.default_rng(seed)
        self.worker.call(lambda: self._switch(task, seed))

    @property
    def arm(self) -> A.Arm:
        return self.arms[self.task]

    def _switch(self, task: str, seed: int) -> None:
        if task not in self.arms:
            self.arms[task] = A.Arm(self.tasks[task], self.kp)
        self.task = task
        self.seed = seed
        self.arm.reset(seed)

    # --- locking -----------------------------------------------------------------------------

    @contextmanager
    def motion(self, context):
        self.check_lease(context)
        if not self.motion_lock.acquire(blocking=False):
            raise Refused(grpc.StatusCode.FAILED_PRECONDITION, "a motion is already in progress")
        try:
            yield
        finally:
            self.motion_lock.release()

    def run(self, fn):
        """`fn()` on the simulation thread."""
        return self.worker.call(fn)

    def between_steps(self) -> None:
        """Called between control steps of a motion: answers the reads queued meanwhile."""
        self.worker.drain()

    def check_lease(self, context) -> None:
        presented = dict(context.invocation_metadata()).get(LEASE_METADATA)
        try:
            self.leases.check(presented)
        except LeaseHeld as e:
            raise Refused(grpc.StatusCode.FAILED_PRECONDITION, str(e)) from e

    # --- conversions -------------------------------------------------------------------------

    def state_pb(self) -> ty.RobotState:
        s = self.arm.state()
        rng = self.noise_rng
        noise = self.variation.wrench_noise
        f = s.force + (rng.normal(0, noise, 3) if noise > 0 else 0)
        t = s.torque + (rng.normal(0, noise, 3) if noise > 0 else 0)
        return ty.RobotState(
            ee_pose=pose_pb(s.ee),
            linear_velocity=vec(s.linear_velocity),
            angular_velocity=vec(s.angular_velocity),
            gripper_width=s.gripper_width,
            gripper_command=GRIPPER_PB[s.gripper_command],
            wrench=ty.Wrench(force=vec(f), torque=vec(t)),
            time_s=s.time_s,
            safety_stop=s.safety_stop,
        )

    def observation_pb(self, image: ty.ImageRequest | None, depth: bool = False) -> ty.Observation:
        size, encoding = image_spec(image)
        rgb, mm = self.arm.capture(size, depth)
        if self.variation.camera_noise > 0:
            noisy = rgb.astype(np.float32) + self.noise_rng.normal(
                0, self.variation.camera_noise, rgb.shape
            )
            rgb = np.clip(np.round(noisy), 0, 255).astype(np.uint8)
        obs = ty.Observation(state=self.state_pb(), wrist_rgb=encode(rgb, encoding))
        if mm is not None:
            obs.wrist_depth.CopyFrom(
                ty.DepthImage(width=size, height=size, data=mm.astype("<u2").tobytes())
            )
        return obs

    def task_info(self, t: TaskSpec) -> sc.TaskInfo:
        return sc.TaskInfo(
            name=t.name,
            description=t.description,
            stages=t.stages,
            step_budget=t.step_budget,
            object_position_range_m=t.position_range_m,
            object_yaw_range_rad=t.yaw_range_rad,
            starts_grasped=False,
            objects=list(t.objects),
        )

    @staticmethod
    def check_variation(v: sc.Variation) -> None:
        """Refuses what the bridge cannot honour, before anything changes."""
        for name in UNSUPPORTED_VARIATION:
            if getattr(v, name):
                raise invalid(
                    f"variation.{name} is not supported by the robosuite bridge "
                    "(robosuite's own placement samplers place its objects)"
                )
        for name, hi in (("lighting", 1.0), ("camera_noise", 64.0), ("wrench_noise", 10.0)):
            x = getattr(v, name)
            if not np.isfinite(x) or x < 0 or x > hi:
                raise invalid(f"variation.{name} must be in [0, {hi}]")

    def apply_variation(self, v: sc.Variation, seed: int) -> None:
        self.variation = v
        self.noise_rng = np.random.default_rng(seed ^ 0x5EED)
        self.arm.set_lighting(v.lighting, v.shadows, seed)


# --- wire helpers ----------------------------------------------------------------------------


def vec(v) -> ty.Vec3:
    return ty.Vec3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def pose_pb(p: Pose) -> ty.Pose:
    w, x, y, z = quaternion_to_wire(p.rotation)
    return ty.Pose(position=vec(p.position), orientation=ty.Quaternion(w=w, x=x, y=y, z=z))


def pose_from_pb(p: ty.Pose, what: str) -> Pose:
    if not p.HasField("orientation"):
        raise invalid(f"{what}.orientation is required")
    q = p.orientation
    try:
        return pose_from_wire(
            (p.position.x, p.position.y, p.position.z), (q.w, q.x, q.y, q.z), what
        )
    except InvalidPose as e:
        raise invalid(str(e)) from e


def image_spec(r: ty.ImageRequest | None) -> tuple[int, int]:
    size = (r.size if r is not None else 0) or 128
    if size not in A.IMAGE_SIZES:
        raise invalid(f"image.size must be one of {list(A.IMAGE_SIZES)} (0 = 128), got {size}")
    enc = (r.encoding if r is not None else 0) or ty.IMAGE_ENCODING_RGB8
    if enc not in (ty.IMAGE_ENCODING_RGB8, ty.IMAGE_ENCODING_PNG):
        raise invalid(f"image.encoding {enc} is not RGB8 or PNG")
    return size, enc


def encode(rgb: np.ndarray, encoding: int) -> ty.Image:
    h, w, _ = rgb.shape
    if encoding == ty.IMAGE_ENCODING_PNG:
        buf = io.BytesIO()
        PilImage.fromarray(rgb).save(buf, format="PNG")
        data = buf.getvalue()
    else:
        data = rgb.tobytes()
    return ty.Image(width=w, height=h, encoding=encoding, data=data)


def finite(x: float, name: str, lo: float, hi: float) -> float:
    if not np.isfinite(x) or x < lo or x > hi:
        raise invalid(f"{name} must be in [{lo}, {hi}], got {x}")
    return float(x)


def handled(fn):
    """Maps `Refused` to its status; anything else to INTERNAL with the message logged."""

    def wrapper(self, request, context):
        try:
            return fn(self, request, context)
        except Refused as e:
            context.abort(e.code, e.message)
        except LeaseInvalid as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        except LeaseHeld as e:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(e))

    wrapper.__name__ = fn.__name__
    return wrapper


def handled_stream(fn):
    def wrapper(self, request, context):
        try:
            yield from fn(self, request, context)
        except Refused as e:
            context.abort(e.code, e.message)

    wrapper.__name__ = fn.__name__
    return wrapper


# --- RobotControl ----------------------------------------------------------------------------


class RobotControl(rc_grpc.RobotControlServicer):
    def __init__(self, bridge: Bridge):
        self.b = bridge

    @handled
    def GetInfo(self, request, context):
        b = self.b
        holder, remaining = b.leases.holder()
        cam, fov = b.run(lambda: (b.arm.camera_in_ee(), b.arm.camera_fov_rad()))
        return rc.RobotInfo(
            name="robosuite Panda (MuJoCo) via miles-robosuite-bridge",
            workspace_min=vec(A.WORKSPACE_MIN),
            workspace_max=vec(A.WORKSPACE_MAX),
            control_period_s=A.CONTROL_PERIOD_S,
            max_force_n=A.MAX_FORCE_N,
            max_torque_nm=A.MAX_TORQUE_NM,
            max_action_translation_m=A.MAX_ACTION_TRANSLATION_M,
            max_action_rotation_rad=A.MAX_ACTION_ROTATION_RAD,
            image_sizes=list(A.IMAGE_SIZES),
            default_image_size=128,
            camera_fov_rad=fov,
            camera_in_ee=pose_pb(cam),
            gripper_max_width=A.GRIPPER_MAX_WIDTH,
            default_position_tolerance_m=A.DEFAULT_POSITION_TOLERANCE_M,
            default_rotation_tolerance_rad=A.DEFAULT_ROTATION_TOLERANCE_RAD,
            boot_id=b.boot_id,
            lease_holder=holder,
            lease_remaining_s=remaining,
        )

    @handled
    def GetState(self, request, context):
        return self.b.run(self.b.state_pb)

    @handled
    def Capture(self, request, context):
        img = request.image if request.HasField("image") else None
        image_spec(img)
        return self.b.run(lambda: self.b.observation_pb(img, depth=request.depth))

    @handled
    def MoveTo(self, request, context):
        if not request.HasField("target"):
            raise invalid("target is required")
        target = pose_from_pb(request.target, "target")
        p = target.position
        if np.any(p < A.WORKSPACE_MIN) or np.any(p > A.WORKSPACE_MAX):
            raise invalid(
                f"target position {np.round(p, 3).tolist()} is outside the workspace "
                f"{A.WORKSPACE_MIN.tolist()}..{A.WORKSPACE_MAX.tolist()}"
            )
        tol_p = finite(request.position_tolerance_m, "position_tolerance_m", 0, 0.1)
        tol_r = finite(request.rotation_tolerance_rad, "rotation_tolerance_rad", 0, 1.0)
        timeout = finite(request.timeout_s, "timeout_s", 0, 120)
        vmax = finite(request.max_linear_speed, "max_linear_speed", 0, 1.0)
        wmax = finite(request.max_angular_speed, "max_angular_speed", 0, 3.0)
        def go():
            arm = self.b.arm
            arm.set_gripper(GRIPPER.get(request.gripper))
            r = arm.move_to(
                target,
                tol_p or A.DEFAULT_POSITION_TOLERANCE_M,
                tol_r or A.DEFAULT_ROTATION_TOLERANCE_RAD,
                timeout,
                vmax or A.DEFAULT_LINEAR_SPEED,
                wmax or A.DEFAULT_ANGULAR_SPEED,
                on_step=self.b.between_steps,
            )
            return rc.MoveToResponse(
                state=self.b.state_pb(),
                settled=r.outcome == "settled",
                outcome=OUTCOMES[r.outcome],
                peak_force_n=r.peak_force_n,
                peak_torque_nm=r.peak_torque_nm,
                position_error_m=r.position_error_m,
                rotation_error_rad=r.rotation_error_rad,
                duration_s=r.duration_s,
            )

        with self.b.motion(context):
            return self.b.run(go)

    @handled
    def ApplyAction(self, request, context):
        delta = (
            pose_from_pb(request.delta, "delta")
            if request.HasField("delta")
            else Pose(np.zeros(3), Rotation.identity())
        )
        dp = float(np.linalg.norm(delta.position))
        dr = float(delta.rotation.magnitude())
        if dp > A.MAX_ACTION_TRANSLATION_M + 1e-9:
            raise invalid(
                f"delta translation {dp:.4f} m exceeds max_action_translation_m "
                f"{A.MAX_ACTION_TRANSLATION_M}"
            )
        if dr > A.MAX_ACTION_ROTATION_RAD + 1e-9:
            raise invalid(
                f"delta rotation {dr:.4f} rad exceeds max_action_rotation_rad "
                f"{A.MAX_ACTION_ROTATION_RAD}"
            )
        duration = finite(request.duration_s, "duration_s", 0, 2.0) or A.CONTROL_PERIOD_S
        observe = request.observe if request.HasField("observe") else None
        if observe is not None:
            image_spec(observe)
        def go():
            arm = self.b.arm
            arm.set_gripper(GRIPPER.get(request.gripper))
            r = arm.apply_action(delta, duration, on_step=self.b.between_steps)
            reply = rc.ApplyActionResponse(
                state=self.b.state_pb(),
                outcome=OUTCOMES[r.outcome],
                peak_force_n=r.peak_force_n,
                peak_torque_nm=r.peak_torque_nm,
            )
            if observe is not None:
                reply.observation.CopyFrom(self.b.observation_pb(observe))
            return reply

        with self.b.motion(context):
            return self.b.run(go)

    @handled_stream
    def StreamObservations(self, request, context):
        rate = request.rate_hz
        if not np.isfinite(rate) or rate <= 0 or rate > 60:
            raise invalid(f"rate_hz must be in (0, 60], got {rate}")
        img = request.image if request.HasField("image") else None
        image_spec(img)
        sent = 0
        # The simulator's clock advances only under motion commands, so frames come at
        # `rate_hz` of wall time; each carries the robot time it was taken at.
        while context.is_active() and (request.max_frames == 0 or sent < request.max_frames):
            t = time.monotonic()
            yield self.b.run(lambda: self.b.observation_pb(img))
            sent += 1
            time.sleep(max(0.0, 1.0 / rate - (time.monotonic() - t)))

    @handled
    def Stop(self, request, context):
        b = self.b
        interrupted = b.motion_lock.locked()
        b.arm.stop_requested = True
        return rc.StopResponse(state=b.run(b.state_pb), interrupted=interrupted)

    @handled
    def AcquireLease(self, request, context):
        ttl = self.b.leases.acquire(request.lease_id, request.holder, request.ttl_s)
        return rc.Lease(holder=request.holder, ttl_s=ttl)

    @handled
    def ReleaseLease(self, request, context):
        return rc.ReleaseLeaseResponse(released=self.b.leases.release(request.lease_id))


# --- SimControl ------------------------------------------------------------------------------


class SimControl(sc_grpc.SimControlServicer):
    def __init__(self, bridge: Bridge):
        self.b = bridge

    @handled
    def ListTasks(self, request, context):
        return sc.ListTasksResponse(tasks=[self.b.task_info(t) for t in self.b.tasks.values()])

    @handled
    def Reset(self, request, context):
        b = self.b
        task = request.task or b.task
        if task not in b.tasks:
            raise invalid(f"unknown task {task!r}; known: {', '.join(b.tasks)}")
        b.check_variation(request.variation)

        def go():
            b._switch(task, request.seed)
            b.apply_variation(request.variation, request.seed)
            log.info("reset %s seed %d", task, request.seed)
            return sc.ResetResponse(task=b.task_info(b.tasks[task]), state=b.state_pb())

        with b.motion(context):
            return b.run(go)

    @handled_stream
    def RunDemonstrator(self, request, context):
        hz = request.record_hz or 10.0
        if not np.isfinite(hz) or hz <= 0 or hz > 60:
            raise invalid(f"record_hz must be in (0, 60], got {request.record_hz}")
        img = request.image if request.HasField("image") else None
        image_spec(img)
        b = self.b
        frames: queue.Queue = queue.Queue()
        with b.motion(context):
            done = b.worker.submit(lambda: demonstrate(b, hz, img, frames, context.is_active))
            while True:
                frame = frames.get()
                if frame is None:
                    break
                yield frame
            done.result()  # the demonstrator's error, if it failed

    @handled
    def GetGroundTruth(self, request, context):
        b = self.b
        return b.run(lambda: ground_truth(b))

    @handled
    def RenderOverview(self, request, context):
        w = request.width or 640
        h = request.height or 480
        if not (16 <= w <= 1920 and 16 <= h <= 1080):
            raise invalid(f"overview size must be within 16x16..1920x1080, got {w}x{h}")
        enc = request.encoding or ty.IMAGE_ENCODING_PNG
        rgb = self.b.run(lambda: self.b.arm.render(w, h, "frontview"))
        return encode(rgb, enc)


class Cancelled(Exception):
    """The client went away mid-demonstration."""


def demonstrate(b: Bridge, hz: float, img, out: queue.Queue, active) -> None:
    """Runs the task's scripted demonstrator on the simulation thread, recording a frame every
    1 / hz of robot time into `out` (None ends the stream)."""
    arm = b.arm
    mark = {"stage": 0, "start": False, "next": float(arm.env.sim.data.time)}

    def record():
        if not active():
            raise Cancelled()
        now = float(arm.env.sim.data.time)
        if now + 1e-9 >= mark["next"]:
            mark["next"] += 1.0 / hz
            out.put(
                sc.DemonstrationFrame(
                    observation=b.observation_pb(img),
                    stage=mark["stage"],
                    stage_start=mark["start"],
                )
            )
            mark["start"] = False

    try:
        for step in arm.task.demonstrator(_Scene(arm)):
            if isinstance(step, Stage):
                mark["stage"], mark["start"] = step.index, True
                continue
            record()  # the frame due now (the very first one before any motion)
            if isinstance(step, Move):
                arm.set_gripper(step.gripper)
                r = arm.move_to(
                    step.pose,
                    A.DEFAULT_POSITION_TOLERANCE_M * 2,
                    A.DEFAULT_ROTATION_TOLERANCE_RAD * 2,
                    0,
                    step.speed,
                    A.DEFAULT_ANGULAR_SPEED,
                    on_step=record,
                )
                if r.outcome in ("force_limit", "workspace_limit"):
                    raise Refused(
                        grpc.StatusCode.ABORTED,
                        f"the demonstrator hit a safety limit ({r.outcome}, "
                        f"peak {r.peak_force_n:.1f} N)",
                    )
            elif isinstance(step, Grip):
                arm.set_gripper(step.command)
                arm.hold(step.wait_s, on_step=record)
        mark["next"] = 0.0
        record()  # where the demonstration ends
    except Cancelled:
        pass
    finally:
        out.put(None)


def ground_truth(b: Bridge) -> sc.GroundTruth:
    """The judge's view of the scene now."""
    arm = b.arm
    objects = []
    for name in arm.task.objects:
        dp, dr = arm.displacement(name)
        objects.append(
            sc.ObjectState(
                name=name, pose=pose_pb(arm.object_pose(name)), moved_m=dp, rotated_rad=dr
            )
        )
    why = arm.disturbance()
    success = arm.success()
    return sc.GroundTruth(
        task=b.task,
        seed=b.seed,
        success=success,
        disturbed=bool(why),
        disturbance=why,
        objects=objects,
        stage=0,
        progress=1.0 if success else 0.0,
    )


class _Scene:
    """Ground truth for the demonstrator (it plays the human)."""

    def __init__(self, arm: A.Arm):
        self.arm = arm

    def object_pose(self, name: str) -> Pose:
        return self.arm.object_pose(name)

    def ee_pose(self) -> Pose:
        return self.arm.state().ee


# --- serving ---------------------------------------------------------------------------------


def serve(
    bridge: Bridge, listen: str, security: Security | None = None
) -> tuple[grpc.Server, int]:
    """Serves RobotControl, SimControl, health and reflection on `listen`, with `security`'s
    token and TLS (none: plaintext, no token — loopback only, `__main__` checks)."""
    security = security or Security()
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=16),
        interceptors=[TokenInterceptor(security.token)] if security.token else [],
        options=[
            ("grpc.max_send_message_length", 64 << 20),
            ("grpc.max_receive_message_length", 64 << 20),
        ],
    )
    rc_grpc.add_RobotControlServicer_to_server(RobotControl(bridge), server)
    sc_grpc.add_SimControlServicer_to_server(SimControl(bridge), server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for name in ("", "miles.v1.RobotControl", "miles.v1.SimControl"):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    names = (
        rc.DESCRIPTOR.services_by_name["RobotControl"].full_name,
        sc.DESCRIPTOR.services_by_name["SimControl"].full_name,
        health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
        reflection.SERVICE_NAME,
    )
    reflection.enable_server_reflection(names, server)
    if security.credentials is not None:
        port = server.add_secure_port(listen, security.credentials)
    else:
        port = server.add_insecure_port(listen)
    if port == 0:
        raise OSError(f"cannot listen on {listen}")
    server.start()
    return server, port

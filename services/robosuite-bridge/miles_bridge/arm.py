"""robosuite's Panda as the arm miles.v1 describes: proprioception, a wrist RGB-D camera, a wrist
force-torque sensor, impedance motions to absolute poses and relative actions per control period.

The arm drives robosuite's operational-space controller (OSC_POSE) with absolute world-frame
targets; one `env.step` is one controller period (1 / CONTROL_HZ). Images are rendered only when
asked for (MuJoCo's offscreen renderer; EGL on a headless machine), so motions cost physics only.
Not thread-safe: the server serialises every call on one lock.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import robosuite  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402
from scipy.spatial.transform import Rotation, Slerp  # noqa: E402

from .frames import BaseFrame, Pose  # noqa: E402
from .tasks import TaskSpec  # noqa: E402

CONTROL_HZ = 20
CONTROL_PERIOD_S = 0.1  # ApplyAction's period: 10 Hz, as in MILES
CAMERA = "robot0_eye_in_hand"
IMAGE_SIZES = (64, 128, 224)
MAX_FORCE_N = 40.0
MAX_TORQUE_NM = 6.0
MAX_ACTION_TRANSLATION_M = 0.05
MAX_ACTION_ROTATION_RAD = 0.3
GRIPPER_MAX_WIDTH = 0.08
DEFAULT_POSITION_TOLERANCE_M = 0.002
DEFAULT_ROTATION_TOLERANCE_RAD = np.deg2rad(1.0)
DEFAULT_LINEAR_SPEED = 0.15
DEFAULT_ANGULAR_SPEED = 1.0
# Tool centre point workspace, contract base frame (in front of the robot, above the table).
WORKSPACE_MIN = np.array([0.20, -0.60, 0.0])
WORKSPACE_MAX = np.array([0.90, 0.60, 0.60])


@dataclass
class State:
    ee: Pose
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray
    gripper_width: float
    gripper_command: str  # "open" | "close"
    force: np.ndarray  # end-effector frame, payload-compensated
    torque: np.ndarray
    time_s: float
    safety_stop: bool


@dataclass
class MotionResult:
    outcome: str  # settled | stalled | timeout | force_limit | workspace_limit | stopped | period_elapsed
    peak_force_n: float
    peak_torque_nm: float
    duration_s: float
    position_error_m: float = 0.0
    rotation_error_rad: float = 0.0


ROBOSUITE_KP = 150.0  # robosuite's own OSC stiffness for the Panda
# The bridge's: OSC's kp is an acceleration gain (1/s²), so 800 is a ~4.5 Hz closed loop — about
# a real Panda's Cartesian impedance (~3000 N/m on ~3 kg). At robosuite's 150 (~2 Hz) a 10 Hz
# relative-action policy is ahead of the hand by a period or more and MoveTo stalls short
# (`python -m miles_bridge.tracking`; docs/results.md has the figures and what it did to MILES).
DEFAULT_KP = 800.0


def controller_config(kp: float = DEFAULT_KP) -> dict:
    """The Panda's default composite controller, its arm switched to absolute world targets at
    stiffness `kp` (critically damped, as robosuite's default)."""
    cfg = load_composite_controller_config(robot="Panda")
    arm = cfg["body_parts"]["right"]
    big = 100.0
    arm.update(
        kp=float(kp),
        kp_limits=[0.0, max(300.0, float(kp))],
        input_type="absolute",
        input_ref_frame="world",
        input_max=big,
        input_min=-big,
        output_max=big,
        output_min=-big,
    )
    return cfg


class Arm:
    """One robosuite environment of one task, driven as a miles.v1 arm."""

    def __init__(self, task: TaskSpec, kp: float = DEFAULT_KP):
        self.task = task
        self.kp = kp
        self.env = robosuite.make(
            task.env_name,
            robots="Panda",
            controller_configs=controller_config(kp),
            has_renderer=False,
            has_offscreen_renderer=True,
            use_camera_obs=False,
            use_object_obs=True,
            control_freq=CONTROL_HZ,
            horizon=10**9,
            ignore_done=True,
            hard_reset=False,
            **task.env_kwargs,
        )
        self.robot = self.env.robots[0]
        self.seed = 0
        self.stop_requested = False
        self._lights = None  # robosuite's own light directions and intensities
        self._reset_bookkeeping()

    # --- scene -------------------------------------------------------------------------------

    def reset(self, seed: int) -> None:
        """robosuite's own reset with its placement samplers and the robot's initial
        configuration drawn from `seed`."""
        self.seed = seed
        rng = np.random.default_rng(seed)
        self.env.rng = rng
        if getattr(self.env, "placement_initializer", None) is not None:
            _seed_sampler(self.env.placement_initializer, rng)
        self.env.reset()
        self._reset_bookkeeping()
        # Settle: hold the initial pose for a moment, then tare the force-torque sensor as a
        # real arm does before a task (the hand's own weight is not an external wrench).
        for _ in range(int(0.5 * CONTROL_HZ)):
            self._step()
        self._tare()
        self.rest = {n: self.object_pose_world(n) for n in self.task.objects}

    def _reset_bookkeeping(self) -> None:
        sim = self.env.sim
        self.site = self.robot.eef_site_id["right"]
        sid = sim.model.sensor_name2id(self.robot.gripper["right"].important_sensors["force_ee"])
        self.ft_site = int(sim.model._model.sensor_objid[sid])
        p, r = self._tcp_world()
        self.target_world = (p.copy(), r)
        self.gripper_cmd = "open"
        self.safety_stop = False
        self.force_bias_world = np.zeros(3)
        self.torque_bias_local = np.zeros(3)
        self.base = BaseFrame(self._base_origin())
        self.rest = {}

    def _base_origin(self) -> np.ndarray:
        base = np.array(self.robot.base_pos, dtype=float)
        table = getattr(self.env, "table_offset", np.array([0.0, 0.0, 0.8]))
        return np.array([base[0], base[1], float(table[2])])

    def object_pose_world(self, name: str) -> tuple[np.ndarray, Rotation]:
        sim = self.env.sim
        body = sim.model.body_name2id(self.task.objects[name])
        pos = np.array(sim.data.body_xpos[body])
        w, x, y, z = sim.data.body_xquat[body]
        return pos, Rotation.from_quat([x, y, z, w])

    def object_pose(self, name: str) -> Pose:
        p, r = self.object_pose_world(name)
        return self.base.from_world(p, r)

    def set_lighting(self, jitter: float, shadows: bool, seed: int) -> None:
        """The scene's lights as robosuite made them, their direction and intensity jittered by
        `jitter` in [0, 1] (drawn from `seed`), casting shadows or not."""
        model = self.env.sim.model
        if self._lights is None:
            self._lights = (np.array(model.light_dir), np.array(model.light_diffuse))
        direction, diffuse = self._lights
        rng = np.random.default_rng(seed ^ 0x11647)
        d = direction + jitter * rng.uniform(-0.5, 0.5, direction.shape)
        model.light_dir[:] = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        scale = 1 + jitter * rng.uniform(-0.4, 0.4, (len(diffuse), 1))
        model.light_diffuse[:] = np.clip(diffuse * scale, 0, 1)
        model.light_castshadow[:] = 1 if shadows else 0
        # The renderer reads the lights' world directions from the data, computed by the
        # forward kinematics: recompute them now, not at the next step.
        self.env.sim.forward()

    # --- sensors -----------------------------------------------------------------------------

    def _tcp_world(self) -> tuple[np.ndarray, Rotation]:
        d = self.env.sim.data
        p = np.array(d.site_xpos[self.site])
        r = Rotation.from_matrix(np.array(d.site_xmat[self.site]).reshape(3, 3))
        return p, r

    def _raw_wrench_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Sensor force and torque rotated into the world, torque about the tool centre point."""
        d = self.env.sim.data
        r_ft = np.array(d.site_xmat[self.ft_site]).reshape(3, 3)
        f = r_ft @ np.array(self.robot.ee_force["right"])
        t = r_ft @ np.array(self.robot.ee_torque["right"])
        lever = np.array(d.site_xpos[self.ft_site]) - np.array(d.site_xpos[self.site])
        return f, t + np.cross(lever, f)

    def _tare(self) -> None:
        f, t = self._raw_wrench_world()
        _, r = self._tcp_world()
        self.force_bias_world = f
        self.torque_bias_local = r.inv().apply(t)

    def wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """External wrench at the tool centre point, end-effector frame, tared."""
        f, t = self._raw_wrench_world()
        _, r = self._tcp_world()
        inv = r.inv()
        return inv.apply(f - self.force_bias_world), inv.apply(t) - self.torque_bias_local

    def state(self) -> State:
        d = self.env.sim.data
        p, r = self._tcp_world()
        f, t = self.wrench()
        return State(
            ee=self.base.from_world(p, r),
            linear_velocity=np.array(d.get_site_xvelp(self.env.sim.model.site_id2name(self.site))),
            angular_velocity=np.array(d.get_site_xvelr(self.env.sim.model.site_id2name(self.site))),
            gripper_width=self.gripper_width(),
            gripper_command=self.gripper_cmd,
            force=f,
            torque=t,
            time_s=float(d.time),
            safety_stop=self.safety_stop,
        )

    def gripper_width(self) -> float:
        q = self.env.sim.data.qpos[self.robot._ref_gripper_joint_pos_indexes["right"]]
        return float(min(GRIPPER_MAX_WIDTH, abs(q[0]) + abs(q[1])))

    def render(self, width: int, height: int, camera: str, depth: bool = False):
        """MuJoCo's offscreen render of `camera`, top row first: RGB, and with `depth` the
        normalised depth buffer too. Each task's environment has its own GL context: make this
        one current first (the bridge keeps several environments on one thread)."""
        sim = self.env.sim
        sim._render_context_offscreen.gl_ctx.make_current()
        if depth:
            rgb, z = sim.render(width=width, height=height, camera_name=camera, depth=True)
            return np.ascontiguousarray(rgb[::-1]), np.ascontiguousarray(np.asarray(z)[::-1])
        rgb = sim.render(width=width, height=height, camera_name=camera)
        return np.ascontiguousarray(rgb[::-1])

    def capture(self, size: int, depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Wrist RGB (size², top row first) and, when asked, depth in millimetres (uint16)."""
        if depth:
            rgb, z = self.render(size, size, CAMERA, depth=True)
            metres = _depth_metres(self.env.sim.model, z)
            mm = np.clip(np.round(metres * 1000.0), 0, 65535).astype(np.uint16)
            return rgb, mm
        return self.render(size, size, CAMERA), None

    def camera_in_ee(self) -> Pose:
        """The wrist camera's pose in the end-effector frame (MuJoCo cameras look along -z)."""
        sim = self.env.sim
        cam = sim.model.camera_name2id(CAMERA)
        pc = np.array(sim.data.cam_xpos[cam])
        rc = Rotation.from_matrix(np.array(sim.data.cam_xmat[cam]).reshape(3, 3))
        p, r = self._tcp_world()
        # The contract's camera frame looks along +z (image x right, y down): flip MuJoCo's.
        flip = Rotation.from_euler("x", np.pi)
        return Pose(r.inv().apply(pc - p), r.inv() * rc * flip)

    def camera_fov_rad(self) -> float:
        sim = self.env.sim
        return float(np.deg2rad(sim.model.cam_fovy[sim.model.camera_name2id(CAMERA)]))

    # --- motion ------------------------------------------------------------------------------

    def set_gripper(self, command: str | None) -> None:
        if command in ("open", "close"):
            self.gripper_cmd = command

    def _step(self) -> None:
        p, r = self.target_world
        g = 1.0 if self.gripper_cmd == "close" else -1.0
        self.env.step(np.concatenate([p, r.as_rotvec(), [g]]))

    def _hold_here(self) -> None:
        self.target_world = self._tcp_world()

    def _limits_hit(self) -> tuple[str | None, float, float]:
        f, t = self.wrench()
        fn, tn = float(np.linalg.norm(f)), float(np.linalg.norm(t))
        if fn > MAX_FORCE_N or tn > MAX_TORQUE_NM:
            return "force_limit", fn, tn
        p, _ = self._tcp_world()
        pc = p - self.base.origin
        if np.any(pc < WORKSPACE_MIN - 0.02) or np.any(pc > WORKSPACE_MAX + 0.02):
            return "workspace_limit", fn, tn
        return None, fn, tn

    def _control_step(self, on_step) -> tuple[str | None, float, float]:
        """One controller period towards the current target; what interrupted the motion, if
        anything (a safety limit holds the arm where it is; so does a Stop), and the wrench."""
        self._step()
        if on_step is not None:
            on_step()
        hit, fn, tn = self._limits_hit()
        if hit:
            self._hold_here()
            self.safety_stop = True
            return hit, fn, tn
        if self.stop_requested:
            self._hold_here()
            return "stopped", fn, tn
        return None, fn, tn

    def move_to(
        self,
        target: Pose,
        position_tolerance_m: float,
        rotation_tolerance_rad: float,
        timeout_s: float,
        max_linear_speed: float,
        max_angular_speed: float,
        on_step: Callable[[], None] | None = None,
    ) -> MotionResult:
        """Impedance motion to an absolute pose along a straight, speed-limited path; returns
        when it settles, stalls, times out, is stopped, or a safety limit holds it."""
        self.safety_stop = False
        self.stop_requested = False
        goal_p, goal_r = self.base.to_world(target)
        start_p, start_r = self.target_world
        dist = float(np.linalg.norm(goal_p - start_p))
        ang = float((start_r.inv() * goal_r).magnitude())
        travel = max(dist / max_linear_speed, ang / max_angular_speed, 1e-6)
        if timeout_s <= 0:
            timeout_s = travel + 3.0
        dt = 1.0 / CONTROL_HZ
        t0 = float(self.env.sim.data.time)
        peak_f = peak_t = 0.0
        best = (np.inf, np.inf)
        last_progress = t0
        outcome = "timeout"
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([start_r, goal_r]))
        k = 0
        while True:
            k += 1
            s = min(1.0, k * dt / travel)
            self.target_world = (start_p + s * (goal_p - start_p), slerp([s])[0])
            interrupted, fn, tn = self._control_step(on_step)
            peak_f, peak_t = max(peak_f, fn), max(peak_t, tn)
            now = float(self.env.sim.data.time)
            if interrupted:
                outcome = interrupted
                break
            ep, er = self.base.from_world(*self._tcp_world()).error_to(target)
            if s >= 1.0:
                st = self.state()
                still = np.linalg.norm(st.linear_velocity) < 0.01 and np.linalg.norm(
                    st.angular_velocity
                ) < 0.05
                if ep <= position_tolerance_m and er <= rotation_tolerance_rad and still:
                    outcome = "settled"
                    break
                if ep < best[0] - 2e-4 or er < best[1] - 2e-3:
                    best = (min(ep, best[0]), min(er, best[1]))
                    last_progress = now
                elif now - last_progress > 0.5 and still:
                    outcome = "stalled"
                    break
            if now - t0 >= timeout_s:
                outcome = "timeout"
                break
        ep, er = self.base.from_world(*self._tcp_world()).error_to(target)
        return MotionResult(outcome, peak_f, peak_t, float(self.env.sim.data.time) - t0, ep, er)

    def apply_action(
        self, delta: Pose, duration_s: float, on_step: Callable[[], None] | None = None
    ) -> MotionResult:
        """One relative action in the end-effector frame: target = current target * delta,
        held for `duration_s`."""
        self.safety_stop = False
        self.stop_requested = False
        p, r = self.target_world
        self.target_world = (p + r.apply(delta.position), r * delta.rotation)
        t0 = float(self.env.sim.data.time)
        peak_f = peak_t = 0.0
        outcome = "period_elapsed"
        for _ in range(max(1, int(round(duration_s * CONTROL_HZ)))):
            interrupted, fn, tn = self._control_step(on_step)
            peak_f, peak_t = max(peak_f, fn), max(peak_t, tn)
            if interrupted:
                outcome = interrupted
                break
        return MotionResult(outcome, peak_f, peak_t, float(self.env.sim.data.time) - t0)

    def hold(self, seconds: float, on_step: Callable[[], None] | None = None) -> None:
        for _ in range(max(1, int(round(seconds * CONTROL_HZ)))):
            self._step()
            if on_step is not None:
                on_step()

    # --- judge -------------------------------------------------------------------------------

    def success(self) -> bool:
        return bool(self.env._check_success())

    def holds(self, name: str) -> bool:
        obj = _object_model(self.env, self.task.objects[name])
        if obj is None:
            return False
        return bool(self.env._check_grasp(gripper=self.robot.gripper["right"], object_geoms=obj))

    def displacement(self, name: str) -> tuple[float, float]:
        p0, r0 = self.rest[name]
        p, r = self.object_pose_world(name)
        return float(np.linalg.norm(p - p0)), float((r0.inv() * r).magnitude())

    def disturbance(self) -> str:
        """Why the scene counts as disturbed ("" when it does not): a fixture moved, or an
        object the task only grasps was knocked while not held, before success."""
        for name in self.task.still:
            dp, dr = self.displacement(name)
            if dp > 0.005 or dr > np.deg2rad(3):
                return f"{name} moved {dp * 1000:.1f} mm / {np.rad2deg(dr):.1f}°"
        if self.success():
            return ""
        for name in self.task.handled:
            dp, dr = self.displacement(name)
            if (dp > 0.005 or dr > np.deg2rad(3)) and not self.holds(name):
                return f"{name} knocked {dp * 1000:.1f} mm / {np.rad2deg(dr):.1f}° without a grasp"
        return ""


def _depth_metres(model, z: np.ndarray) -> np.ndarray:
    """MuJoCo's normalised depth buffer as metres along the optical axis."""
    extent = model.stat.extent
    near = model.vis.map.znear * extent
    far = model.vis.map.zfar * extent
    return near / (1.0 - z * (1.0 - near / far))


def _seed_sampler(sampler, rng) -> None:
    """Seed a robosuite placement sampler (and the samplers a sequential one holds)."""
    sampler.rng = rng
    for child in getattr(sampler, "samplers", {}).values():
        _seed_sampler(child, rng)


def _object_model(env, body: str):
    """The robosuite object whose root body is `body` (for `_check_grasp`)."""
    for value in vars(env).values():
        candidates = value if isinstance(value, list) else [value]
        for c in candidates:
            if getattr(c, "root_body", None) == body:
                return c
    return None

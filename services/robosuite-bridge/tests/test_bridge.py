"""The bridge over real gRPC on loopback: determinism, demonstrators, validation, motion rules."""

import math
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from grpc_health.v1 import health_pb2, health_pb2_grpc
from miles.v1 import (
    robot_control_pb2 as rc,
    robot_control_pb2_grpc as rc_grpc,
    sim_control_pb2 as sc,
    sim_control_pb2_grpc as sc_grpc,
    types_pb2 as ty,
)

from miles_bridge import tasks
from miles_bridge.server import Bridge, serve

# The plug-ins shipped beside the bridge (its README's "Adding a task").
SHIPPED = Path(__file__).resolve().parent.parent / "plugins"

PLUGIN = '''
from miles_bridge.tasks import TaskSpec
from miles_bridge.tasks.lift import demonstrate

TASK = TaskSpec(
    name="lift_plugin",
    description="Lift, loaded as a plug-in",
    env_name="Lift",
    objects={"cube": "cube_main"},
    handled=["cube"],
    demonstrator=demonstrate,
)
'''


@pytest.fixture(scope="module")
def plugin(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("plugin") / "lift_plugin.py"
    path.write_text(PLUGIN)
    return path


@pytest.fixture(scope="module")
def channel(plugin):
    shipped = tasks.load_module(SHIPPED / "nut_assembly_square_narrow.py")
    bridge = Bridge(tasks.builtin() + tasks.load_module(plugin) + shipped, "lift", 0)
    server, port = serve(bridge, "127.0.0.1:0")
    ch = grpc.insecure_channel(f"127.0.0.1:{port}")
    yield ch
    ch.close()
    server.stop(grace=None)


@pytest.fixture
def robot(channel):
    return rc_grpc.RobotControlStub(channel)


@pytest.fixture
def sim(channel):
    return sc_grpc.SimControlStub(channel)


def down(x, y, z) -> ty.Pose:
    # The grip site pointing down (x along the world's y), as the built-in demonstrators use.
    return ty.Pose(
        position=ty.Vec3(x=x, y=y, z=z),
        orientation=ty.Quaternion(w=0.0, x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0),
    )


def code_of(call) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value.code()


def test_reset_is_deterministic_per_seed(sim):
    def poses(seed):
        sim.Reset(sc.ResetRequest(task="lift", seed=seed))
        gt = sim.GetGroundTruth(sc.GetGroundTruthRequest())
        return [(o.pose.position.x, o.pose.position.y, o.pose.orientation.z) for o in gt.objects]

    a, b, c = poses(7), poses(7), poses(8)
    assert a == b
    assert a != c


# One case per task, so that `pytest -n 2` (the test command) spreads them over the cores.
@pytest.mark.parametrize("t", tasks.builtin(), ids=lambda t: t.name)
def test_every_builtin_demonstrator_solves_its_task_by_robosuites_check(sim, t):
    for seed in (1, 2, 3):
        sim.Reset(sc.ResetRequest(task=t.name, seed=seed))
        frames = list(
            sim.RunDemonstrator(
                sc.RunDemonstratorRequest(record_hz=10, image=ty.ImageRequest(size=64))
            )
        )
        gt = sim.GetGroundTruth(sc.GetGroundTruthRequest())
        assert gt.success, f"{t.name} seed {seed}: {gt}"
        assert not gt.disturbed, gt.disturbance
        times = [f.observation.state.time_s for f in frames]
        assert len(frames) > 20
        assert np.allclose(np.diff(times)[:-1], 0.1, atol=0.051), times[:5]
        # One marked start per stage, in order (Self-Replay's bottlenecks).
        assert [f.stage for f in frames if f.stage_start] == list(range(len(t.stages)))
        img = frames[0].observation.wrist_rgb
        assert (img.width, img.height, len(img.data)) == (64, 64, 64 * 64 * 3)


def test_bad_input_is_invalid_argument_naming_the_field(robot, sim):
    sim.Reset(sc.ResetRequest(task="lift", seed=0))
    nan = down(float("nan"), 0, 0.2)
    assert code_of(lambda: robot.MoveTo(rc.MoveToRequest(target=nan))) == grpc.StatusCode.INVALID_ARGUMENT
    skew = down(0.5, 0, 0.2)
    skew.orientation.w = 0.5
    assert code_of(lambda: robot.MoveTo(rc.MoveToRequest(target=skew))) == grpc.StatusCode.INVALID_ARGUMENT
    far = down(2.0, 0, 0.2)
    assert code_of(lambda: robot.MoveTo(rc.MoveToRequest(target=far))) == grpc.StatusCode.INVALID_ARGUMENT
    big = rc.ApplyActionRequest(delta=ty.Pose(position=ty.Vec3(z=0.5), orientation=ty.Quaternion(w=1)))
    assert code_of(lambda: robot.ApplyAction(big)) == grpc.StatusCode.INVALID_ARGUMENT
    odd = rc.CaptureRequest(image=ty.ImageRequest(size=100))
    assert code_of(lambda: robot.Capture(odd)) == grpc.StatusCode.INVALID_ARGUMENT
    assert code_of(lambda: sim.Reset(sc.ResetRequest(task="NoSuchTask"))) == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(grpc.RpcError) as e:
        sim.Reset(sc.ResetRequest(task="lift", variation=sc.Variation(distractors=2)))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "distractors" in e.value.details()


def test_a_second_motion_while_one_runs_is_failed_precondition_and_reads_go_on(robot, sim):
    sim.Reset(sc.ResetRequest(task="lift", seed=0))
    start = robot.GetState(rc.GetStateRequest()).ee_pose.position
    # 15 cm at 2 cm/s: 7.5 s of robot time, over a second of wall time even on an idle CPU.
    slow = rc.MoveToRequest(target=down(start.x, start.y + 0.15, start.z), max_linear_speed=0.02)
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("r", robot.MoveTo(slow)))
    t.start()
    # Under way (reads are answered between its control steps): the hand has moved 5 mm.
    deadline = time.monotonic() + 30
    while robot.GetState(rc.GetStateRequest()).ee_pose.position.y < start.y + 0.005:
        assert time.monotonic() < deadline, "the first motion never started"
        time.sleep(0.02)
    assert "r" not in result, "the first motion ended before it was under way"
    second = rc.MoveToRequest(target=down(start.x, start.y, start.z))
    assert code_of(lambda: robot.MoveTo(second)) == grpc.StatusCode.FAILED_PRECONDITION
    during = robot.GetState(rc.GetStateRequest())
    assert during.time_s > 0
    t.join()
    assert result["r"].settled, result["r"]
    assert abs(result["r"].state.ee_pose.position.y - (start.y + 0.15)) < 0.003


def test_a_held_lease_refuses_other_drivers(robot, sim):
    lease = "a" * 20
    robot.AcquireLease(rc.AcquireLeaseRequest(lease_id=lease, holder="pytest", ttl_s=5))
    try:
        assert code_of(lambda: sim.Reset(sc.ResetRequest(task="lift"))) == grpc.StatusCode.FAILED_PRECONDITION
        sim.Reset(sc.ResetRequest(task="lift"), metadata=[("x-miles-lease", lease)])
        assert robot.GetInfo(rc.GetInfoRequest()).lease_holder == "pytest"
    finally:
        robot.ReleaseLease(rc.ReleaseLeaseRequest(lease_id=lease))


def test_depth_and_wrench_are_what_a_wrist_rgbd_and_ft_sensor_give(robot, sim):
    sim.Reset(sc.ResetRequest(task="lift", seed=0))
    obs = robot.Capture(rc.CaptureRequest(image=ty.ImageRequest(size=64), depth=True))
    depth = np.frombuffer(obs.wrist_depth.data, dtype="<u2").reshape(64, 64)
    cam_height = obs.state.ee_pose.position.z
    # The table is seen below the camera: tens of centimetres, never zero.
    assert 0.05 < depth[32, 32] / 1000 < cam_height + 0.2
    assert np.linalg.norm([obs.state.wrench.force.x, obs.state.wrench.force.y, obs.state.wrench.force.z]) < 1.0
    # Pressing down into the table: the wrist feels it along the approach axis, and the safety
    # limit stops the arm.
    p = obs.state.ee_pose.position
    r = robot.MoveTo(rc.MoveToRequest(target=down(p.x, p.y, 0.0), max_linear_speed=0.1))
    assert r.outcome in (rc.MOTION_OUTCOME_FORCE_LIMIT, rc.MOTION_OUTCOME_STALLED), r
    assert r.peak_force_n > 5


def test_a_plugin_task_loads_and_serves_health_and_reflection(channel, sim):
    names = [t.name for t in sim.ListTasks(sc.ListTasksRequest()).tasks]
    assert "lift_plugin" in names and "lift" in names
    sim.Reset(sc.ResetRequest(task="lift_plugin", seed=3))
    overview = sim.RenderOverview(sc.RenderOverviewRequest(width=160, height=120))
    assert overview.data[:4] == b"\x89PNG"
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "miles.v1.RobotControl", "miles.v1.SimControl"):
        reply = health.Check(health_pb2.HealthCheckRequest(service=service))
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
    sim.Reset(sc.ResetRequest(task="lift", seed=0))


def test_lighting_and_camera_noise_change_the_image_and_nominal_comes_back(robot, sim):
    def image(variation):
        sim.Reset(sc.ResetRequest(task="lift", seed=5, variation=variation))
        obs = robot.Capture(rc.CaptureRequest(image=ty.ImageRequest(size=64)))
        return np.frombuffer(obs.wrist_rgb.data, dtype=np.uint8).astype(int)

    nominal = image(sc.Variation())
    lit = image(sc.Variation(lighting=1.0, camera_noise=4.0, shadows=True))
    assert np.abs(lit - nominal).mean() > 1.0
    assert np.array_equal(image(sc.Variation()), nominal)


def test_the_controller_stiffness_is_the_one_asked_for_and_the_default_lags_less_than_robosuites():
    from miles_bridge import arm as A
    from miles_bridge.tracking import move, step_response
    from miles_bridge.frames import Pose as P

    lift = {t.name: t for t in tasks.builtin()}["lift"]
    moved = {}
    assert A.DEFAULT_KP == 800.0
    for kp in (A.ROBOSUITE_KP, A.DEFAULT_KP):
        arm = A.Arm(lift, kp)
        arm.reset(11000)
        assert arm.robot.part_controllers["right"].kp[0] == pytest.approx(kp)
        home = arm.state().ee
        move(arm, P(home.position + np.array([0.0, 0.0, -0.05]), home.rotation))
        moved[kp] = step_response(arm)
        arm.env.close()
    # A 5 mm step: the stiffer arm is further along after one period and no less settled later.
    assert moved[800.0][0] > moved[A.ROBOSUITE_KP][0] + 0.5, moved
    assert abs(moved[800.0][2] - 5.0) < 0.5, moved


def test_the_narrowed_nut_plugin_draws_the_nut_within_its_range_and_its_demonstration_succeeds(sim):
    ys, yaws = [], []
    for seed in (1, 2, 3, 4):
        sim.Reset(sc.ResetRequest(task="nut_assembly_square_narrow", seed=seed))
        gt = sim.GetGroundTruth(sc.GetGroundTruthRequest())
        nut = next(o.pose for o in gt.objects if o.name == "nut")
        q = nut.orientation
        ys.append(nut.position.y)
        yaws.append(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_euler("xyz", degrees=True)[2])
    # robosuite's default draws y over 11.5 cm and the yaw over the whole turn.
    assert max(ys) - min(ys) <= 0.02 + 1e-3, ys
    assert all(abs(y) <= 10.0 + 0.5 for y in yaws), yaws
    list(sim.RunDemonstrator(sc.RunDemonstratorRequest(record_hz=10, image=ty.ImageRequest(size=64))))
    assert sim.GetGroundTruth(sc.GetGroundTruthRequest()).success

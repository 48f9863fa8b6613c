"""`python -m miles_bridge.tracking [--task lift] [--kp 150 800] [--seed 11000]`: how closely the
arm follows what miles asks of it, per controller stiffness.

MILES' policy commands one relative action per 0.1 s period and is trained on the hand's
*measured* motion per period, so an arm that lags its target turns the commands into smaller,
delayed motions. For each stiffness this prints, on a validation scene, driving `Arm` directly
(the arm, not the transport):
- a 5 mm ApplyAction step from rest: the hand's motion along it after 1, 2 and 5 periods;
- a MoveTo 3 cm / 3° away: its outcome and the error left;
- collection's recorded return (Algorithm 2: straight back at 4 cm/s, each period's action from the
  hand's measured pose to the next setpoint): the largest gap between target and hand, and where
  the return ends against the waypoint;
- wall seconds per robot second.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from . import arm as A
from . import tasks
from .frames import Pose

STEP_M = 0.005
PERIOD_S = A.CONTROL_PERIOD_S


def settle(arm: A.Arm, seconds: float = 1.0) -> None:
    arm.apply_action(Pose(np.zeros(3), Rotation.identity()), seconds)


def move(arm: A.Arm, target: Pose) -> A.MotionResult:
    return arm.move_to(target, 0.002, np.deg2rad(1.0), 0.0, 0.05, 0.5)


def step_response(arm: A.Arm) -> list[float]:
    """The hand's motion (mm) along a 5 mm step of the end-effector's x, after 1, 2, 5 periods."""
    settle(arm)
    start = arm.state().ee
    axis = start.rotation.apply([1.0, 0.0, 0.0])
    arm.apply_action(Pose(np.array([STEP_M, 0.0, 0.0]), Rotation.identity()), PERIOD_S)
    out, done = [], 1
    for periods in (1, 2, 5):
        while done < periods:
            settle(arm, PERIOD_S)
            done += 1
        out.append(1000.0 * float(np.dot(arm.state().ee.position - start.position, axis)))
    return out


def collection_return(arm: A.Arm, w: Pose, start: Pose) -> tuple[float, float]:
    """Algorithm 2's recorded return from `start` to `w`: the largest target-to-hand gap (mm)
    and the hand's distance from `w` when the last period ends (mm)."""
    move(arm, start)
    here0 = arm.state().ee
    dist = float(np.linalg.norm(w.position - here0.position))
    ang = float((here0.rotation.inv() * w.rotation).magnitude())
    steps = int(max(np.ceil(dist / (0.04 * PERIOD_S)), np.ceil(ang / (0.4 * PERIOD_S)), 1))
    slerp = Slerp([0.0, 1.0], Rotation.concatenate([here0.rotation, w.rotation]))
    here, gap = here0, 0.0
    for i in range(1, steps + 1):
        s = i / steps
        setpoint = Pose(here0.position + s * (w.position - here0.position), slerp([s])[0])
        arm.apply_action(here.inverse().compose(setpoint), PERIOD_S)
        here = arm.state().ee
        target = arm.base.from_world(*arm.target_world)
        gap = max(gap, 1000.0 * float(np.linalg.norm(target.position - here.position)))
    return gap, 1000.0 * float(np.linalg.norm(here.position - w.position))


def measure(task: tasks.TaskSpec, kp: float, seed: int) -> str:
    arm = A.Arm(task, kp)
    arm.reset(seed)
    t0, r0 = time.perf_counter(), float(arm.env.sim.data.time)
    home = arm.state().ee
    w = Pose(home.position + np.array([0.0, 0.0, -0.05]), home.rotation)
    move(arm, w)
    steps = step_response(arm)
    off = w.compose(Pose(np.array([0.02, -0.02, 0.01]), Rotation.from_rotvec([0.03, -0.03, 0.02])))
    settle(arm)
    m = move(arm, off)
    gap, end = collection_return(arm, w, off)
    wall = (time.perf_counter() - t0) / max(1e-9, float(arm.env.sim.data.time) - r0)
    arm.env.close()
    return (
        f"  kp {kp:6.0f}   step {steps[0]:4.1f} / {steps[1]:4.1f} / {steps[2]:4.1f} mm   "
        f"MoveTo {m.outcome:<8} {1000 * m.position_error_m:4.1f} mm {np.rad2deg(m.rotation_error_rad):4.2f}°   "
        f"return gap {gap:5.1f} mm, ends {end:4.1f} mm off   {wall:4.2f} s/s"
    )


def main() -> None:
    ap = argparse.ArgumentParser(prog="miles_bridge.tracking", description=__doc__)
    ap.add_argument("--task", default="lift")
    ap.add_argument("--kp", type=float, nargs="+", default=[A.ROBOSUITE_KP, A.DEFAULT_KP])
    ap.add_argument("--seed", type=int, default=11000, help="a validation scene")
    args = ap.parse_args()
    task = {t.name: t for t in tasks.builtin()}[args.task]
    print(
        f"miles-robosuite-bridge tracking, task {args.task}, seed {args.seed}: a {STEP_M * 1000:.0f} mm "
        f"step after 1 / 2 / 5 periods of {PERIOD_S} s; MoveTo 3 cm / 3°; collection's return"
    )
    for kp in args.kp:
        print(measure(task, kp, args.seed), flush=True)


if __name__ == "__main__":
    main()

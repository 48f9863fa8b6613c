"""Tasks as plug-ins: what a robosuite environment needs to be served behind miles.v1.

A task module defines `TASK = TaskSpec(...)` (or `TASKS = [...]`): the robosuite environment and
its arguments, the objects GetGroundTruth reports, which of them count for disturbance, and a
scripted demonstrator. The demonstrator is a generator over a `Scene` (ground truth: it plays the
human, so it may read object poses) yielding steps the bridge executes through the same
controller a learner uses; it resumes after each step, so later targets can depend on where the
objects are by then. Load extra tasks with `--task-module FILE` (see the bridge's README).
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol

from ..frames import Pose


@dataclass
class Stage:
    """The demonstration enters stage `index` (its first frame marks the stage's start)."""

    index: int


@dataclass
class Move:
    """Move the tool centre point to `pose` (contract base frame) at `speed` m/s."""

    pose: Pose
    gripper: str | None = None  # "open", "close" or None (keep)
    speed: float = 0.15


@dataclass
class Grip:
    """Open or close the gripper and hold still for `wait_s` seconds."""

    command: str
    wait_s: float = 0.8


Step = Stage | Move | Grip


class Scene(Protocol):
    """What a demonstrator may read: ground truth in the contract's base frame."""

    def object_pose(self, name: str) -> Pose: ...

    def ee_pose(self) -> Pose: ...


@dataclass
class TaskSpec:
    name: str
    description: str
    env_name: str
    # Objects GetGroundTruth reports: contract name -> MuJoCo body name.
    objects: dict[str, str]
    demonstrator: Callable[[Scene], Iterator[Step]]
    env_kwargs: dict = field(default_factory=dict)
    # Objects the task must never move (fixtures): moving one > 5 mm / 3° is a disturbance.
    still: list[str] = field(default_factory=list)
    # Objects the task moves only by grasping: knocked > 5 mm / 3° while not held, before
    # success, is a disturbance.
    handled: list[str] = field(default_factory=list)
    stages: list[str] = field(default_factory=lambda: ["main"])
    step_budget: int = 300
    # robosuite's own placement range, as TaskInfo reports it (per axis / yaw).
    position_range_m: float = 0.0
    yaw_range_rad: float = 0.0


def load_module(path: str | Path) -> list[TaskSpec]:
    """The tasks a plug-in file defines (`TASK` or `TASKS`)."""
    path = Path(path)
    spec = importlib.util.spec_from_file_location(f"miles_bridge_plugin_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"cannot load a task module from {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return _tasks_of(module, str(path))


def builtin() -> list[TaskSpec]:
    """The bridge's own tasks."""
    tasks: list[TaskSpec] = []
    for name in ("lift", "stack", "pick_place_can", "door", "nut_assembly_square"):
        tasks += _tasks_of(importlib.import_module(f"{__name__}.{name}"), name)
    return tasks


def _tasks_of(module, origin: str) -> list[TaskSpec]:
    found = getattr(module, "TASKS", None) or (
        [module.TASK] if hasattr(module, "TASK") else []
    )
    if not found or not all(isinstance(t, TaskSpec) for t in found):
        raise ValueError(f"{origin} defines no TASK = TaskSpec(...) or TASKS = [...]")
    return list(found)

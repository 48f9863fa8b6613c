"""The one thread that owns the MuJoCo simulation.

MuJoCo's offscreen renderer draws through an EGL/OpenGL context bound to the thread that made
it, so every touch of the environment runs here, in order: gRPC handlers hand closures over and
wait for their results (an actor with a job queue, as the Rust services use mpsc + oneshot).
While a motion runs on this thread it calls `drain()` between control steps, so the reads that
queued up meanwhile (GetState, Capture, a stream's frames) are answered mid-motion.
"""

import queue
import threading
from concurrent.futures import Future
from typing import Callable, TypeVar

T = TypeVar("T")


class Worker:
    def __init__(self, name: str = "mujoco"):
        self._jobs: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def call(self, fn: Callable[[], T]) -> T:
        """Runs `fn` on the simulation thread and returns its result (or raises its error)."""
        if threading.current_thread() is self._thread:
            return fn()
        return self.submit(fn).result()

    def submit(self, fn: Callable[[], T]) -> "Future[T]":
        """Queues `fn` for the simulation thread."""
        fut: Future = Future()
        self._jobs.put((fn, fut))
        return fut

    def drain(self) -> None:
        """Runs every job queued now (called by a motion between its control steps)."""
        while True:
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                return
            self._run(job)

    def stop(self) -> None:
        self._jobs.put(None)

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self._run(job)

    @staticmethod
    def _run(job) -> None:
        fn, fut = job
        if not fut.set_running_or_notify_cancel():
            return
        try:
            fut.set_result(fn())
        except BaseException as e:  # noqa: BLE001 — handed back to the caller
            fut.set_exception(e)

"""The arm's lease (miles.v1 RobotControl.AcquireLease): one driver per arm, as miles-sim does."""

import re
import threading
import time

LEASE_METADATA = "x-miles-lease"
_ID = re.compile(r"^[A-Za-z0-9_-]{16,128}$")
DEFAULT_TTL_S = 10.0
MAX_TTL_S = 300.0


class LeaseHeld(Exception):
    """Someone else holds the lease (FAILED_PRECONDITION)."""


class LeaseInvalid(ValueError):
    """A malformed lease request (INVALID_ARGUMENT)."""


class Leases:
    def __init__(self):
        self._lock = threading.Lock()
        self._held: tuple[str, str, float] | None = None  # id, holder, expires (monotonic)

    def _current(self, now: float):
        if self._held is not None and self._held[2] <= now:
            self._held = None
        return self._held

    def acquire(self, lease_id: str, holder: str, ttl_s: float) -> float:
        if not _ID.match(lease_id or ""):
            raise LeaseInvalid("lease_id must be 16-128 characters of [A-Za-z0-9_-]")
        if not holder:
            raise LeaseInvalid("holder must name who drives the arm")
        if ttl_s != ttl_s or ttl_s < 0 or ttl_s > MAX_TTL_S:
            raise LeaseInvalid(f"ttl_s must be in [0, {MAX_TTL_S:.0f}] (0 = {DEFAULT_TTL_S:.0f} s)")
        ttl = ttl_s or DEFAULT_TTL_S
        with self._lock:
            now = time.monotonic()
            held = self._current(now)
            if held is not None and held[0] != lease_id:
                raise LeaseHeld(self._held_message(held, now))
            self._held = (lease_id, holder, now + ttl)
            return ttl

    def release(self, lease_id: str) -> bool:
        with self._lock:
            held = self._current(time.monotonic())
            if held is not None and held[0] == lease_id:
                self._held = None
                return True
            return False

    def check(self, presented: str | None) -> None:
        """May a caller presenting `presented` move the arm?"""
        with self._lock:
            now = time.monotonic()
            held = self._current(now)
            if held is not None and held[0] != presented:
                raise LeaseHeld(self._held_message(held, now))

    def holder(self) -> tuple[str, float]:
        with self._lock:
            now = time.monotonic()
            held = self._current(now)
            return ("", 0.0) if held is None else (held[1], held[2] - now)

    @staticmethod
    def _held_message(held, now: float) -> str:
        return (
            f"the arm is leased to {held[1]} for another {held[2] - now:.1f} s; "
            f"send its id in {LEASE_METADATA} or wait for it to expire"
        )

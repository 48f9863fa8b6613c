"""`python -m miles_bridge --listen 127.0.0.1:0 [--task Lift] [--task-module FILE ...]`"""

import argparse
import logging
import os
import signal
import sys
import threading

from . import tasks
from .arm import DEFAULT_KP
from .server import Bridge, serve

VERSION = "0.1.0"


def main() -> int:
    ap = argparse.ArgumentParser(prog="miles-robosuite-bridge", description=__doc__)
    ap.add_argument("--version", action="version", version=f"%(prog)s {VERSION}")
    ap.add_argument("--listen", default="127.0.0.1:50061", help="address to serve on")
    ap.add_argument("--task", default="lift", help="the task the scene starts with")
    ap.add_argument("--seed", type=int, default=0, help="the start-up scene's seed")
    ap.add_argument(
        "--task-module",
        action="append",
        default=[],
        metavar="FILE",
        help="a Python file defining TASK = TaskSpec(...) or TASKS = [...] (repeatable)",
    )
    ap.add_argument(
        "--kp",
        type=float,
        default=float(os.environ.get("MILES_BRIDGE_KP", DEFAULT_KP)),
        help="the arm controller's stiffness (robosuite's OSC kp, critically damped; default "
        f"$MILES_BRIDGE_KP or {DEFAULT_KP:g}; robosuite's own is 150); `python -m "
        "miles_bridge.tracking` measures what it changes",
    )
    args = ap.parse_args()
    if not 10.0 <= args.kp <= 2000.0:
        ap.error(f"--kp {args.kp}: the stiffness must lie in [10, 2000]")
    host = args.listen.rsplit(":", 1)[0].strip("[]")
    if host not in ("127.0.0.1", "localhost", "::1"):
        # No TLS or token here yet (the Rust servers have both): loopback only.
        ap.error(f"--listen {args.listen}: the bridge serves on loopback only (127.0.0.1, ::1)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    found = tasks.builtin()
    for path in args.task_module:
        found += tasks.load_module(path)
    logging.getLogger("miles_bridge").info("arm stiffness: OSC kp %g", args.kp)
    bridge = Bridge(found, args.task, args.seed, args.kp)
    server, port = serve(bridge, args.listen)
    print(f"miles-robosuite-bridge listening on {args.listen.rsplit(':', 1)[0]}:{port}", flush=True)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    done.wait()
    server.stop(grace=1.0).wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())

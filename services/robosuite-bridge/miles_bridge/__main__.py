"""`python -m miles_bridge --listen 127.0.0.1:0 [--task Lift] [--task-module FILE ...]`

Off loopback it needs TLS and a token, as the Rust servers do: `--tls-cert/--tls-key` (plus
`--client-ca` for mutual TLS) and `--token-file` or `MILES_TOKEN`; `--insecure` waives that on a
trusted network."""

import argparse
import logging
import os
import signal
import sys
import threading

from . import tasks
from .arm import DEFAULT_KP
from .security import Security, load_credentials, load_token, refusal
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
    ap.add_argument("--token-file", help="file with the bearer token calls must carry (else $MILES_TOKEN)")
    ap.add_argument("--tls-cert", help="PEM certificate chain to serve TLS with")
    ap.add_argument("--tls-key", help="PEM private key of --tls-cert")
    ap.add_argument("--client-ca", help="PEM CA client certificates must chain to (mutual TLS)")
    ap.add_argument(
        "--insecure",
        action="store_true",
        help="serve a non-loopback address without TLS or without a token",
    )
    args = ap.parse_args()
    if not 10.0 <= args.kp <= 2000.0:
        ap.error(f"--kp {args.kp}: the stiffness must lie in [10, 2000]")
    try:
        security = Security(
            token=load_token(args.token_file),
            credentials=load_credentials(args.tls_cert, args.tls_key, args.client_ca),
        )
    except (OSError, ValueError) as e:
        ap.error(str(e))
    why = refusal(args.listen, security, args.insecure)
    if why:
        ap.error(why)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    found = tasks.builtin()
    for path in args.task_module:
        found += tasks.load_module(path)
    logging.getLogger("miles_bridge").info("arm stiffness: OSC kp %g", args.kp)
    bridge = Bridge(found, args.task, args.seed, args.kp)
    server, port = serve(bridge, args.listen, security)
    print(f"miles-robosuite-bridge listening on {args.listen.rsplit(':', 1)[0]}:{port}", flush=True)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    done.wait()
    server.stop(grace=1.0).wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())

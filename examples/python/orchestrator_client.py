#!/usr/bin/env python3
"""Drive the miles orchestrator from Python: start a job, watch its progress events until it
ends, read its result; show that a bad request is refused with a clear status.

    python3 examples/python/orchestrator_client.py --addr 127.0.0.1:50053 --kind demo --task open_lid
"""
import argparse
import json
import sys

import grpc
import miles  # pip install clients/python (scripts/python-env.sh does)
from miles.v1 import orchestrator_pb2 as op


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--addr", default="127.0.0.1:50053")
    ap.add_argument("--kind", default="demo", choices=["pipeline", "demo", "collect", "train", "evaluate", "calibrate"])
    ap.add_argument("--task", default="usb_insertion")
    ap.add_argument("--config", default="{}", help="job config overrides (JSON object)")
    args = ap.parse_args()
    with miles.channel(args.addr) as ch:
        jobs = miles.Orchestrator(ch)
        jobs.wait_healthy()
        try:
            jobs.stub.StartJob(op.StartJobRequest(kind=op.JOB_KIND_UNSPECIFIED))
            sys.exit("an unspecified job kind was accepted")
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e
            print(f"bad request refused: {e.code().name}: {e.details()}")
        job = jobs.start(args.kind, task=args.task, config=json.loads(args.config))
        print(f"started {job.id} on {job.task} (run {job.run})")
        for ev in jobs.watch(job.id):
            print(f"  #{ev.seq} [{ev.stage or '-'}] {ev.kind}: {ev.message}")
        try:
            result = jobs.result(job.id)
        except miles.JobFailed as e:
            sys.exit(str(e))
        print(f"{job.id}: SUCCEEDED")
        print("result:", json.dumps(result)[:300])
        listed = [j.id for j in jobs.list()]
        assert job.id in listed, listed


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Drive the miles orchestrator from Python: start a job, watch its progress events until it
ends, read its result; show that a bad request is refused with a clear status.

    python3 examples/python/orchestrator_client.py --addr 127.0.0.1:50053 --kind demo --task open_lid
"""
import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)  # generated stubs live in examples/python/miles/v1/

import grpc  # noqa: E402
from miles import connect  # noqa: E402

from miles.v1 import orchestrator_pb2 as op, orchestrator_pb2_grpc as op_grpc  # noqa: E402
from client import wait_healthy  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--addr", default="127.0.0.1:50053")
    ap.add_argument("--kind", default="demo", choices=["pipeline", "demo", "collect", "train", "evaluate", "calibrate"])
    ap.add_argument("--task", default="usb_insertion")
    ap.add_argument("--config", default="{}", help="job config overrides (JSON object)")
    args = ap.parse_args()
    with connect.channel(args.addr) as ch:
        wait_healthy(ch, service="miles.v1.Orchestrator")
        orch = op_grpc.OrchestratorStub(ch)
        try:
            orch.StartJob(op.StartJobRequest(kind=op.JOB_KIND_UNSPECIFIED))
            sys.exit("an unspecified job kind was accepted")
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e
            print(f"bad request refused: {e.code().name}: {e.details()}")
        kind = getattr(op, "JOB_KIND_" + args.kind.upper())
        job = orch.StartJob(op.StartJobRequest(kind=kind, task=args.task, config_json=args.config))
        print(f"started {job.id} on {job.task} (run {job.run})")
        for ev in orch.WatchJob(op.WatchJobRequest(id=job.id)):
            print(f"  #{ev.seq} [{ev.stage or '-'}] {ev.kind}: {ev.message}")
        job = orch.GetJob(op.GetJobRequest(id=job.id))
        state = op.JobState.Name(job.state)
        print(f"{job.id}: {state}")
        if job.state != op.JOB_STATE_SUCCEEDED:
            sys.exit(f"job ended {state}: {job.error}")
        result = json.loads(job.result_json)
        print("result:", json.dumps(result)[:300])
        listed = [j.id for j in orch.ListJobs(op.ListJobsRequest()).jobs]
        assert job.id in listed, listed


if __name__ == "__main__":
    main()

"""miles' gRPC services from Python, on stubs generated from the contract (`proto/`) when the
package is built.

    import miles

    with miles.channel("127.0.0.1:50051") as ch:       # MILES_TOKEN / MILES_CA honoured
        robot = miles.Robot(ch)
        robot.wait_healthy()
        print(robot.state().ee_pose)
        png = robot.capture(size=128).wrist_rgb.data

    with miles.channel("127.0.0.1:50053") as ch:
        jobs = miles.Orchestrator(ch)
        job = jobs.start("demo", task="open_lid")
        for event in jobs.watch(job.id):
            print(event.stage, event.message)
        result = jobs.result(job.id)                  # raises JobFailed unless it succeeded

The generated messages and stubs are `miles.v1.*_pb2` / `*_pb2_grpc` for whatever the small API
here does not cover.
"""

from .client import JobFailed, Orchestrator, Perception, Robot, pose, wait_healthy
from .connect import channel

__all__ = ["channel", "wait_healthy", "pose", "Robot", "Perception", "Orchestrator", "JobFailed"]

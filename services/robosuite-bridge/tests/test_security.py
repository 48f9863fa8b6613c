"""The bridge's token and TLS over real gRPC: the same rules as the Rust servers."""

import subprocess
import sys
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from miles.v1 import robot_control_pb2 as rc, robot_control_pb2_grpc as rc_grpc

from miles_bridge import tasks
from miles_bridge.security import Security, load_credentials, refusal
from miles_bridge.server import Bridge, serve

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """A lab CA, server and client certificates and a token, by the project's own script."""
    d = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(ROOT / "deploy/make-certs.sh"), str(d)], check=True)
    return d


@pytest.fixture(scope="module")
def secured(certs):
    """A bridge with TLS and a token on loopback: its port and token."""
    token = (certs / "token").read_text().strip()
    credentials = load_credentials(str(certs / "server.pem"), str(certs / "server.key"), None)
    server, port = serve(
        Bridge(tasks.builtin(), "lift", 0), "127.0.0.1:0", Security(token, credentials)
    )
    yield port, token
    server.stop(grace=None)


def tls(certs: Path, port: int) -> grpc.Channel:
    ca = (certs / "ca.pem").read_bytes()
    return grpc.secure_channel(f"localhost:{port}", grpc.ssl_channel_credentials(ca))


def status_of(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value


def test_every_call_but_health_needs_the_token(certs, secured):
    port, token = secured
    with tls(certs, port) as ch:
        robot = rc_grpc.RobotControlStub(ch)
        for metadata in ([], [("authorization", f"Bearer {token}x")], [("authorization", token)]):
            e = status_of(lambda: robot.GetInfo(rc.GetInfoRequest(), metadata=metadata))
            assert e.code() == grpc.StatusCode.UNAUTHENTICATED, e
            assert "bearer token" in e.details()
        # A server-streaming call is refused alike.
        stream = robot.StreamObservations(rc.StreamObservationsRequest())
        e = status_of(lambda: next(stream))
        assert e.code() == grpc.StatusCode.UNAUTHENTICATED
        info = robot.GetInfo(rc.GetInfoRequest(), metadata=[("authorization", f"Bearer {token}")])
        assert info.boot_id
        health = health_pb2_grpc.HealthStub(ch)
        reply = health.Check(health_pb2.HealthCheckRequest(service="miles.v1.RobotControl"))
        assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_a_tls_bridge_does_not_speak_plaintext(secured):
    port, _ = secured
    with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
        health = health_pb2_grpc.HealthStub(ch)
        e = status_of(lambda: health.Check(health_pb2.HealthCheckRequest(), timeout=5))
        assert e.code() == grpc.StatusCode.UNAVAILABLE


def test_off_loopback_needs_tls_and_a_token_unless_insecure(certs):
    credentials = load_credentials(str(certs / "server.pem"), str(certs / "server.key"), None)
    why = refusal("0.0.0.0:1", Security(), False)
    assert why and "has no TLS and no token:" in why
    why = refusal("10.0.0.5:1", Security(token="t"), False)
    assert why and "has no TLS:" in why
    assert refusal("0.0.0.0:1", Security("t", credentials), False) is None
    assert refusal("0.0.0.0:1", Security(), True) is None
    assert refusal("127.0.0.1:1", Security(), False) is None
    assert refusal("[::1]:1", Security(), False) is None
    # The command line refuses before it builds a scene.
    bridge_dir = Path(__file__).resolve().parents[1]
    r = subprocess.run(
        [sys.executable, "-m", "miles_bridge", "--listen", "0.0.0.0:0"],
        cwd=bridge_dir,
        env={"PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "not loopback" in r.stderr and "--insecure" in r.stderr

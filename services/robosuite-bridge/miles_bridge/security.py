"""Token and TLS for the bridge, by the rules of the Rust servers (miles_proto::security).

Every call but health and reflection must carry `authorization: Bearer <token>` when the bridge
has a token (UNAUTHENTICATED otherwise); TLS (optionally mutual) through gRPC's own SSL
credentials. A non-loopback address is refused unless the bridge has both, or `--insecure`
says the network is trusted: safe by default, zero-config on loopback.
"""

from __future__ import annotations

import hmac
import os
from dataclasses import dataclass
from pathlib import Path

import grpc

# Open without a token: a Kubernetes gRPC probe cannot send one, and the schema is public.
OPEN_PREFIXES = (
    "/grpc.health.v1.Health/",
    "/grpc.reflection.v1.ServerReflection/",
    "/grpc.reflection.v1alpha.ServerReflection/",
)

LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclass
class Security:
    token: str | None = None
    credentials: grpc.ServerCredentials | None = None

    @property
    def tls(self) -> bool:
        return self.credentials is not None


def host_of(listen: str) -> str:
    return listen.rsplit(":", 1)[0].strip("[]")


def load_token(token_file: str | None) -> str | None:
    """The token from `--token-file`, else `MILES_TOKEN`; None when neither is set."""
    if token_file:
        token = Path(token_file).read_text().strip()
        if not token:
            raise ValueError(f"--token-file {token_file} is empty")
        return token
    return os.environ.get("MILES_TOKEN", "").strip() or None


def load_credentials(
    cert: str | None, key: str | None, client_ca: str | None
) -> grpc.ServerCredentials | None:
    """TLS credentials from PEM files (mutual TLS with a client CA); None without a cert."""
    if cert is None and key is None:
        if client_ca:
            raise ValueError("--client-ca needs --tls-cert and --tls-key")
        return None
    if cert is None or key is None:
        raise ValueError("--tls-cert and --tls-key go together")
    ca = Path(client_ca).read_bytes() if client_ca else None
    return grpc.ssl_server_credentials(
        [(Path(key).read_bytes(), Path(cert).read_bytes())],
        root_certificates=ca,
        require_client_auth=ca is not None,
    )


def refusal(listen: str, security: Security, insecure: bool) -> str | None:
    """Why the bridge must not serve `listen` with `security` (None: it may)."""
    if host_of(listen) in LOOPBACK or insecure:
        return None
    missing = [n for n, ok in (("TLS", security.tls), ("token", security.token)) if not ok]
    if not missing:
        return None
    return (
        f"--listen {listen} is not loopback and the bridge has no {' and no '.join(missing)}: "
        "give --tls-cert/--tls-key and --token-file (or MILES_TOKEN), or --insecure on a "
        "trusted network"
    )


class TokenInterceptor(grpc.ServerInterceptor):
    """UNAUTHENTICATED unless the call carries the bearer token (compared in constant time)."""

    def __init__(self, token: str):
        self._expected = f"Bearer {token}".encode()

        def deny(_request, context):
            context.abort(
                grpc.StatusCode.UNAUTHENTICATED,
                "this server needs a bearer token: send `authorization: Bearer <token>` "
                "(MILES_TOKEN)",
            )

        self._deny = grpc.unary_unary_rpc_method_handler(deny)
        self._deny_stream = grpc.unary_stream_rpc_method_handler(deny)

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method.startswith(OPEN_PREFIXES):
            return continuation(handler_call_details)
        sent = dict(handler_call_details.invocation_metadata or ()).get("authorization", "")
        if hmac.compare_digest(sent.encode(), self._expected):
            return continuation(handler_call_details)
        handler = continuation(handler_call_details)
        streaming = handler is not None and handler.response_streaming
        return self._deny_stream if streaming else self._deny

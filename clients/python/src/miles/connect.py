"""How a Python client reaches a miles server: the same settings as the Rust clients.

MILES_TOKEN   bearer token sent on every call (`authorization: Bearer <token>`)
MILES_CA      PEM CA file: turns TLS on and verifies the server against it
MILES_TLS_DOMAIN  name the server's certificate is issued to, if not the address's host
MILES_LEASE   arm lease id to present on motions (x-miles-lease), when this client holds it
"""
import os

import grpc


class _Headers(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor):
    """Adds fixed metadata to every call (gRPC refuses call credentials without TLS)."""

    def __init__(self, headers):
        self._headers = headers

    def _with(self, details):
        metadata = list(details.metadata or []) + self._headers
        return details._replace(metadata=metadata)

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._with(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._with(details), request)


def channel(addr, options=(), token=None, ca=None, lease=None):
    """A channel to `addr` with TLS when a CA is given and the token on every call."""
    token = token or os.environ.get("MILES_TOKEN")
    ca = ca or os.environ.get("MILES_CA")
    lease = lease or os.environ.get("MILES_LEASE")
    options = list(options)
    domain = os.environ.get("MILES_TLS_DOMAIN")
    if domain:
        options.append(("grpc.ssl_target_name_override", domain))
    if ca:
        with open(ca, "rb") as f:
            creds = grpc.ssl_channel_credentials(root_certificates=f.read())
        ch = grpc.secure_channel(addr, creds, options=options)
    else:
        ch = grpc.insecure_channel(addr, options=options)
    headers = []
    if token:
        headers.append(("authorization", f"Bearer {token}"))
    if lease:
        headers.append(("x-miles-lease", lease))
    return grpc.intercept_channel(ch, _Headers(headers)) if headers else ch

"""The client's errors: a call the server refused, a session it would not open, an answer that
breaks the protocol.

Only the unary calls and `StopCheckClient.open_session` raise; `Session.step` turns every failure
into a fail-closed STOP instead, because a controller must never be left without a decision.
"""

from __future__ import annotations

import grpc


class PolicyStopError(Exception):
    """A call to the server failed; `code` is the gRPC status code, `details` its message."""

    def __init__(self, code: grpc.StatusCode, details: str, *, rpc: str = ""):
        self.code = code
        self.details = details
        self.rpc = rpc
        where = f"{rpc}: " if rpc else ""
        super().__init__(f"{where}{code.name}: {details}")

    @classmethod
    def from_rpc_error(cls, error: grpc.RpcError, rpc: str) -> "PolicyStopError":
        return cls(rpc_error_code(error), rpc_error_details(error), rpc=rpc)

    def __reduce__(self):
        # Exceptions pickle as cls(*args) by default, which this signature refuses; a worker
        # process's error must reach its parent intact (a multiprocessing pool hangs otherwise).
        return _rebuild_error, (type(self), self.code, self.details, self.rpc)


def _rebuild_error(cls: type, code: grpc.StatusCode, details: str, rpc: str) -> PolicyStopError:
    return cls(code, details, rpc=rpc)


class SessionOpenError(PolicyStopError):
    """The server refused to open a StopCheck session (NOT_FOUND, ALREADY_EXISTS, ...)."""


class ProtocolError(Exception):
    """The server's answers do not fit the requests sent."""


def rpc_error_code(error: grpc.RpcError) -> grpc.StatusCode:
    code = getattr(error, "code", None)
    return code() if callable(code) else grpc.StatusCode.UNKNOWN


def rpc_error_details(error: grpc.RpcError) -> str:
    details = getattr(error, "details", None)
    return (details() if callable(details) else None) or str(error)

"""One StopCheck call: a request queue feeding gRPC, and one reader thread that pushes everything
it receives, and last how the stream ended, onto a response queue.

A step waits on that queue with its own deadline, so a late or missing answer never holds up the
controller, and the step that is waiting learns at once that the stream broke. The stream knows
nothing of steps or decisions, so a reconnect can open a fresh one and replay on it.
"""

from __future__ import annotations

import dataclasses
import itertools
import queue
import threading
from collections.abc import Iterator, Sequence

import grpc

from policystop.client.errors import rpc_error_code, rpc_error_details
from policystop.v1 import policystop_pb2 as pb
from policystop.v1 import policystop_pb2_grpc as pb_grpc

READER_THREAD_PREFIX = "policystop-stopcheck-reader"
# The response header naming the server replica that holds a stream (server/src/service.rs).
REPLICA_HEADER = "policystop-replica"


_HALF_CLOSE = object()


@dataclasses.dataclass(frozen=True)
class StreamEnd:
    """The stream is over: `code` OK after the server closed it normally."""

    code: grpc.StatusCode
    details: str


class StopCheckStream:
    """One StopCheck call: a request queue feeding gRPC, a reader thread filling a response queue.

    Knows nothing about steps or decisions, so a reconnect can open a fresh one and replay.
    """

    _ids = itertools.count()

    def __init__(self, stub: pb_grpc.PolicyStopStub, metadata: Sequence[tuple[str, str]] | None):
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._responses: queue.SimpleQueue = queue.SimpleQueue()
        self.ended = threading.Event()
        self.end: StreamEnd | None = None
        self._call = stub.StopCheck(self._request_iterator(), metadata=metadata)
        self._reader = threading.Thread(target=self._read, daemon=True,
                                        name=f"{READER_THREAD_PREFIX}-{next(self._ids)}")
        self._reader.start()

    def _request_iterator(self) -> Iterator[pb.StopCheckRequest]:
        # Runs on grpc's request-consumer thread; returns (half-close) on the sentinel, which
        # close()/cancel() and the end of the reader always put, so that thread never hangs here.
        while True:
            request = self._requests.get()
            if request is _HALF_CLOSE:
                return
            yield request

    def _read(self) -> None:
        try:
            for response in self._call:
                self._responses.put(response)
            end = StreamEnd(grpc.StatusCode.OK, "")
        except grpc.RpcError as error:
            end = StreamEnd(rpc_error_code(error), rpc_error_details(error))
        except Exception as error:  # noqa: BLE001 -- the reader must always report an end
            end = StreamEnd(grpc.StatusCode.UNKNOWN, f"reader failed: {error!r}")
        self.end = end
        self._responses.put(end)
        self.ended.set()
        self._requests.put(_HALF_CLOSE)

    def send(self, request: pb.StopCheckRequest) -> None:
        self._requests.put(request)

    def get(self, timeout_s: float) -> pb.StopCheckResponse | StreamEnd | None:
        """The next response or the stream's end; None if nothing arrived within timeout_s."""
        try:
            return self._responses.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    def replica(self) -> str | None:
        """The replica that answered this stream (its `policystop-replica` header), or None from a
        server that names none. Blocks until the response headers arrive: call it once the
        stream has answered."""
        for key, value in self._call.initial_metadata() or ():
            if key == REPLICA_HEADER:
                return value
        return None

    def half_close(self) -> None:
        self._requests.put(_HALF_CLOSE)

    def cancel(self) -> None:
        self._call.cancel()
        self._requests.put(_HALF_CLOSE)

    def join(self, timeout_s: float) -> bool:
        self._reader.join(timeout_s)
        return not self._reader.is_alive()


def cancel_all(streams: list[StopCheckStream]) -> None:
    for stream in list(streams):
        stream.cancel()

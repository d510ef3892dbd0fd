"""Reconnect and replay: reopening a broken session's stream under the same episode id, replaying
every step the server had accepted and checking that the replay reproduces the recorded decisions.

A reconnect must never make a step late, so an attempt keeps its state and goes on in slices, each
within one step's deadline; and it must never resume on another model than the one the session
began with, so a replay that does not reproduce the detector hash, the indices and the scores is
final. Failed attempts back off exponentially. What a broken stream means for the session (its
fail-closed answers, whether it may reconnect at all) is the session's business.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import grpc

from policystop.client.ledger import StepLedger, replay_matches
from policystop.client.stream import StopCheckStream, StreamEnd
from policystop.client.values import DetectorInfo, FailClosedCause
from policystop.v1 import policystop_pb2 as pb
from policystop.v1 import policystop_pb2_grpc as pb_grpc

# Open/stream statuses after which a reconnect cannot help: the request itself is refused.
PERMANENT_CODES = frozenset({
    grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND,
    grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.PERMISSION_DENIED,
    grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.UNIMPLEMENTED,
})
# Breaks after which reopening the session may help.
RECONNECTABLE_CAUSES = frozenset({FailClosedCause.UNAVAILABLE, FailClosedCause.RPC_ERROR,
                                  FailClosedCause.STREAM_ENDED})
# First retry at once, then this initial backoff doubling up to the maximum (seconds).
DEFAULT_RECONNECT_BACKOFF_S = (0.05, 1.0)


@dataclasses.dataclass
class _Reopen:
    """A reconnect in progress: the fresh stream, whether it is open, how much is replayed."""

    stream: StopCheckStream
    progress_at: float
    opened: bool = False
    replayed: int = 0


@dataclasses.dataclass(frozen=True)
class ReopenFailure:
    """Why an attempt failed: a status (None where the server answered but wrongly) and a detail;
    `protocol` for answers the protocol does not allow, `mismatch` for a replay that did not
    reproduce the recorded decisions."""

    code: grpc.StatusCode | None
    detail: str
    protocol: bool = False
    mismatch: bool = False

    @property
    def final(self) -> bool:
        """No later attempt can do better."""
        return self.mismatch or self.protocol or self.code in PERMANENT_CODES


class Reconnector:
    """One session's reconnect attempts: the one in progress, their count and the backoff."""

    def __init__(self, stub: pb_grpc.PolicyStopStub, metadata: Sequence[tuple[str, str]] | None,
                 *, open_deadline_s: float, backoff_s: tuple[float, float],
                 streams: list[StopCheckStream]):
        self._stub = stub
        self._metadata = metadata
        self._open_deadline_s = open_deadline_s
        # The session's live streams (what its finalizer cancels): a fresh stream joins them.
        self._streams = streams
        self.attempts = 0
        self._reopen: _Reopen | None = None
        self._backoff_initial_s, self._backoff_max_s = backoff_s
        self._backoff_s = self._backoff_initial_s
        self._next_attempt = 0.0

    def backoff_left_s(self) -> float:
        """How long until the next attempt may start (<= 0: now); 0 while one is in progress."""
        return 0.0 if self._reopen is not None else self._next_attempt - time.monotonic()

    def advance(self, deadline: float, open_request: Callable[[], pb.StopCheckRequest],
                ledger: StepLedger, module_sha256: str) -> StopCheckStream | ReopenFailure | None:
        """Moves reconnection on (open, then replay) until it is done or `deadline` passes.

        Returns the fresh stream once it has replayed every accepted step of `ledger` with the
        recorded results, the failure that ended the attempt, or None to go on later (also while
        backing off). Keeps its state across calls, so a reopen that needs longer than one step
        deadline goes on during the next step.
        """
        now = time.monotonic()
        if self._reopen is None:
            if now < self._next_attempt:
                return None
            self.attempts += 1
            self._reopen = _Reopen(StopCheckStream(self._stub, self._metadata), now)
            self._streams.append(self._reopen.stream)
            self._reopen.stream.send(open_request())
        reopen = self._reopen
        steps = ledger.accepted_steps
        while True:
            if time.monotonic() - reopen.progress_at > self._open_deadline_s:
                return self._failed(ReopenFailure(grpc.StatusCode.DEADLINE_EXCEEDED,
                                                  f"no progress within {self._open_deadline_s} s"))
            response = reopen.stream.get(min(deadline, reopen.progress_at + self._open_deadline_s)
                                         - time.monotonic())
            if response is None:
                if time.monotonic() >= deadline:
                    return None   # go on at the next step
                continue
            reopen.progress_at = time.monotonic()
            if isinstance(response, StreamEnd):
                code = response.code if response.code != grpc.StatusCode.OK \
                    else grpc.StatusCode.UNKNOWN
                return self._failed(ReopenFailure(code, response.details or "stream ended"))
            kind = response.WhichOneof("kind")
            if not reopen.opened:
                if kind != "opened":
                    return self._failed(ReopenFailure(None, f"expected opened, got {kind}",
                                                      protocol=True))
                info = DetectorInfo.from_proto(response.opened.detector)
                if info.module_sha256 != module_sha256:
                    return self._failed(ReopenFailure(
                        None, f"the reopened detector has module sha256 {info.module_sha256}, "
                        f"the session began with {module_sha256}", mismatch=True))
                reopen.opened = True
                for step in steps:
                    reopen.stream.send(pb.StopCheckRequest(step=step))
            elif kind != "decision":
                return self._failed(ReopenFailure(None, f"unexpected {kind} during the replay",
                                                  protocol=True))
            else:
                msg, k = response.decision, reopen.replayed
                if k >= len(steps):
                    return self._failed(ReopenFailure(None, "more replay answers than steps",
                                                      protocol=True))
                replayed = msg.score if msg.HasField("score") else None
                if msg.index != steps[k].index or not msg.accepted or \
                        not replay_matches(ledger.accepted_scores[k], replayed):
                    return self._failed(ReopenFailure(
                        None, f"replayed step {steps[k].index} answered index {msg.index}, "
                        f"accepted={msg.accepted}, score {replayed} "
                        f"where {ledger.accepted_scores[k]} was recorded", mismatch=True))
                reopen.replayed += 1
            if reopen.opened and reopen.replayed == len(steps):
                self._reopen = None
                self._backoff_s = self._backoff_initial_s
                self._next_attempt = 0.0
                return reopen.stream

    def cancel(self) -> StopCheckStream | None:
        """Cancels the attempt in progress, if any; returns its stream."""
        reopen, self._reopen = self._reopen, None
        if reopen is None:
            return None
        reopen.stream.cancel()
        return reopen.stream

    def _failed(self, failure: ReopenFailure) -> ReopenFailure:
        stream = self.cancel()
        if stream is not None:
            self._streams.remove(stream)
        if not failure.final:
            self._next_attempt = time.monotonic() + self._backoff_s
            self._backoff_s = min(self._backoff_s * 2, self._backoff_max_s)
        return failure

"""High-level client of the policystop server (proto/policystop/v1/policystop.proto).

A controller opens one `Session` per episode and calls `Session.step(obs, action)` every control
step. The session is **fail-closed**: whatever goes wrong between the controller and the server (a
missed step deadline, an unavailable server, a broken stream, any gRPC error) is answered with a
STOP `Decision` marked `fail_closed=True`; `step` never raises. Once a session has said STOP, every
later decision of that session says STOP too (the server's sticky stop, extended to the client's
own fail-closed stops).

Reconnect and replay (`open_session(..., reconnect=True)`): when the stream breaks (server
restarted, connection lost, idle timeout), the session keeps failing closed on every step while it
reopens a session with the same episode id on a fresh stream, replays every step the server had
accepted, checks that the replayed decisions match the recorded ones (same detector hash, same
indices, same scores) and then resumes. Reconnection never makes a step late: each `step` spends at
most its own deadline on it (opening, replaying), so a long replay spans several steps; attempts
follow an exponential backoff. After a resumption the scores are those of an uninterrupted run, but
**the halt stays sticky**: a session that failed closed keeps answering `stop=True` (reason
FAIL_CLOSED, `resumed=True`) until the caller explicitly calls `Session.resume()`, which clears the
client's own fail-closed stop (never a stop the server decided). A controller that halted the robot
must decide itself that it is safe to go on.

This module deliberately does not import torch: a robot-side controller needs only grpcio and numpy.

Threading: each session owns one bidirectional gRPC stream, fed from a request queue and read by one
reader thread that pushes everything it receives onto a response queue; `step` waits on that queue
with the step deadline. `close()` half-closes the stream and joins the reader thread.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import itertools
import math
import os
import queue
import threading
import time
import weakref
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

import grpc
import numpy as np

from policystop.v1 import policystop_pb2 as pb
from policystop.v1 import policystop_pb2_grpc as pb_grpc

__all__ = [
    "CalibrationInfo",
    "Decision",
    "DetectorInfo",
    "EpisodeScores",
    "FailClosedCause",
    "PolicyStopError",
    "Session",
    "SessionOpenError",
    "StopCheckClient",
    "StopReason",
]

READER_THREAD_PREFIX = "policystop-stopcheck-reader"


# --------------------------------------------------------------------------------------------
# Errors and value types
# --------------------------------------------------------------------------------------------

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
        return cls(_rpc_error_code(error), _rpc_error_details(error), rpc=rpc)

    def __reduce__(self):
        # Exceptions pickle as cls(*args) by default, which this signature refuses; a worker
        # process's error must reach its parent intact (a multiprocessing pool hangs otherwise).
        return _rebuild_error, (type(self), self.code, self.details, self.rpc)


def _rebuild_error(cls: type, code: grpc.StatusCode, details: str, rpc: str) -> PolicyStopError:
    return cls(code, details, rpc=rpc)


class SessionOpenError(PolicyStopError):
    """The server refused to open a StopCheck session (NOT_FOUND, ALREADY_EXISTS, ...)."""


class StopReason(enum.StrEnum):
    """Why a decision says stop: the server's `StopReason` without its prefix, plus FAIL_CLOSED."""

    UNSPECIFIED = "UNSPECIFIED"
    THRESHOLD_CROSSED = "THRESHOLD_CROSSED"
    INVALID_SHAPE = "INVALID_SHAPE"
    NON_FINITE_INPUT = "NON_FINITE_INPUT"
    STEP_OUT_OF_ORDER = "STEP_OUT_OF_ORDER"
    HORIZON_EXCEEDED = "HORIZON_EXCEEDED"
    DETECTOR_FAILURE = "DETECTOR_FAILURE"
    # Client side only: the session stopped because the server could not answer in time or at all.
    FAIL_CLOSED = "FAIL_CLOSED"

    @classmethod
    def from_proto(cls, value: int) -> "StopReason":
        name = pb.StopReason.Name(value)  # ValueError for a value this client does not know
        return cls(name.removeprefix("STOP_REASON_"))


class FailClosedCause(enum.StrEnum):
    """Why the client answered STOP on its own instead of relaying a server decision."""

    # No answer within the step deadline (the stream may still be fine; the late answer is dropped).
    DEADLINE_EXCEEDED = "DEADLINE_EXCEEDED"
    # The stream ended with UNAVAILABLE (server down, connection lost, server shutting down).
    UNAVAILABLE = "UNAVAILABLE"
    # The stream ended with another gRPC status (see `Decision.status_code`).
    RPC_ERROR = "RPC_ERROR"
    # The server ended the stream with OK while the client still wanted to step.
    STREAM_ENDED = "STREAM_ENDED"
    # The server answered something the protocol does not allow (wrong index, a second `opened`).
    PROTOCOL_ERROR = "PROTOCOL_ERROR"
    # step() after close().
    SESSION_CLOSED = "SESSION_CLOSED"
    # The observation/action could not be turned into float vectors; nothing was sent.
    INVALID_CLIENT_INPUT = "INVALID_CLIENT_INPUT"
    # A reconnect's replay did not reproduce the recorded decisions (another detector bundle, other
    # scores): the session stays broken for good.
    REPLAY_MISMATCH = "REPLAY_MISMATCH"


@dataclasses.dataclass(frozen=True)
class Decision:
    """The answer to one step: the server's `StepDecision`, or a client-side fail-closed STOP."""

    index: int
    stop: bool
    # Aggregated prefix score; None when the server rejected the step or the client failed closed.
    score: float | None
    # Threshold in force at this step (+inf past the calibrated horizon); None when fail-closed.
    threshold: float | None
    # The cause that first latched stop in this session (UNSPECIFIED while not stopped).
    reason: StopReason
    # The step at which stop latched; None while not stopped.
    stop_index: int | None
    # Whether the server buffered and scored this step.
    accepted: bool
    # Why the step was rejected or why the client failed closed, for people.
    detail: str
    server_latency_us: int
    fail_closed: bool = False
    fail_closed_cause: FailClosedCause | None = None
    # The gRPC status that ended the stream, where that is why the client failed closed.
    status_code: grpc.StatusCode | None = None
    # Client-observed time from sending the step (or entering step()) to this decision.
    client_latency_s: float = 0.0
    # A server decision on a stream that the client reopened and replayed after an outage.
    resumed: bool = False


@dataclasses.dataclass(frozen=True)
class CalibrationInfo:
    method: str
    alpha: float
    n_episodes: int
    source: str
    thresholds: tuple[float, ...]
    # Episodes that set the conformal quantile; None where the bundle does not say.
    n_conformal: int | None


@dataclasses.dataclass(frozen=True)
class DetectorInfo:
    name: str
    kind: str
    obs_dim: int
    act_dim: int
    max_horizon: int
    # As in the manifest: "instantaneous" or "running_max" ("unspecified" if the server says so).
    aggregation: str
    calibration: CalibrationInfo | None
    module_sha256: str
    torch_version: str
    schema_version: int

    @classmethod
    def from_proto(cls, info: pb.DetectorInfo) -> "DetectorInfo":
        calibration = None
        if info.HasField("calibration"):
            c = info.calibration
            calibration = CalibrationInfo(method=c.method, alpha=c.alpha, n_episodes=c.n_episodes,
                                          source=c.source, thresholds=tuple(c.thresholds),
                                          n_conformal=c.n_conformal or None)
        aggregation = pb.Aggregation.Name(info.aggregation).removeprefix("AGGREGATION_").lower()
        return cls(name=info.name, kind=info.kind, obs_dim=info.obs_dim, act_dim=info.act_dim,
                   max_horizon=info.max_horizon, aggregation=aggregation, calibration=calibration,
                   module_sha256=info.module_sha256, torch_version=info.torch_version,
                   schema_version=info.schema_version)


@dataclasses.dataclass(frozen=True)
class EpisodeScores:
    episode_id: str
    # Aggregated score after every step, float32 [T].
    scores: np.ndarray
    # First step whose score exceeds its threshold; None if none or the detector is uncalibrated.
    stop_index: int | None


# --------------------------------------------------------------------------------------------
# Pure helpers (unit-tested without a server)
# --------------------------------------------------------------------------------------------

def as_float_vector(values: Any) -> list[float]:
    """A flat list of floats for a proto `repeated float`.

    NaN/Inf pass through: judging the input is the server's job (NON_FINITE_INPUT).
    """
    array = np.asarray(values, dtype=np.float32)
    return array.reshape(-1).tolist()


def episode_arrays(episode: Any) -> tuple[np.ndarray, np.ndarray]:
    """(obs [T,Do], act [T,Da]) float32 from a pair or from an object with `.state`/`.action`."""
    if hasattr(episode, "state") and hasattr(episode, "action"):
        obs, act = episode.state, episode.action
    else:
        obs, act = episode
    obs = np.asarray(obs, dtype=np.float32)
    act = np.asarray(act, dtype=np.float32)
    if obs.ndim != 2 or act.ndim != 2:
        raise ValueError(f"episode arrays must be [T, D]; got obs {obs.shape}, act {act.shape}")
    return obs, act


def episode_to_proto(episode_id: str, obs: np.ndarray, act: np.ndarray) -> pb.Episode:
    # The server checks that T matches the array sizes, so `length` comes from the observations.
    return pb.Episode(episode_id=episode_id, length=obs.shape[0],
                      observations=obs.reshape(-1).tolist(), actions=act.reshape(-1).tolist())


@dataclasses.dataclass(frozen=True)
class _Latch:
    """The first stop of a session: its reason and step."""

    reason: StopReason
    index: int


def decision_from_proto(msg: pb.StepDecision, latch: _Latch | None,
                        client_latency_s: float, *, resumed: bool = False) -> Decision:
    """A server decision, made sticky with respect to an earlier client-side (fail-closed) stop.

    The server's own stops are sticky in its answers already; a fail-closed stop is one the server
    knows nothing of, so the client reports it as the session's first stop from then on. On a
    `resumed` (reopened and replayed) stream the server knows only the replayed steps, not a stop
    that a rejected step latched on the old stream, so there every latch of the client holds.
    """
    reason = StopReason.from_proto(msg.reason)
    stop_index = msg.stop_index if msg.HasField("stop_index") else None
    stop = msg.stop
    if latch is not None and (resumed or latch.reason == StopReason.FAIL_CLOSED):
        stop, reason, stop_index = True, latch.reason, latch.index
    return Decision(index=msg.index, stop=stop, score=msg.score if msg.HasField("score") else None,
                    threshold=msg.threshold, reason=reason, stop_index=stop_index,
                    accepted=msg.accepted, detail=msg.detail,
                    server_latency_us=msg.server_latency_us, client_latency_s=client_latency_s,
                    resumed=resumed)


def fail_closed_decision(index: int, cause: FailClosedCause, detail: str, latch: _Latch | None,
                         status_code: grpc.StatusCode | None = None,
                         client_latency_s: float = 0.0) -> Decision:
    reason, stop_index = (latch.reason, latch.index) if latch else (StopReason.FAIL_CLOSED, index)
    return Decision(index=index, stop=True, score=None, threshold=None, reason=reason,
                    stop_index=stop_index, accepted=False, detail=detail, server_latency_us=0,
                    fail_closed=True, fail_closed_cause=cause, status_code=status_code,
                    client_latency_s=client_latency_s)


class ProtocolError(Exception):
    """The server's answers do not fit the requests sent."""


@dataclasses.dataclass
class _PendingStep:
    ticket: int
    index: int
    request: pb.Step


class StepLedger:
    """Which steps were sent and which answered, and what the server expects next.

    The server answers every step exactly once and in order, so the k-th decision received answers
    the k-th step sent; that decision must carry the index of that step. Tickets (a per-session
    sequence number) rather than indices identify the current step, so a late answer to an earlier
    attempt with the same index (a step re-sent after a missed deadline) is never mistaken for it.
    """

    def __init__(self) -> None:
        self._tickets = itertools.count()
        self._pending: collections.deque[_PendingStep] = collections.deque()
        # Index the server expects next: advances only on accepted steps.
        self.next_index = 0
        # Accepted steps in order and their scores: what a reconnect replays and checks.
        self.accepted_steps: list[pb.Step] = []
        self.accepted_scores: list[float | None] = []
        # The session's first stop of any origin, and the first stop the server itself decided.
        self.latch: _Latch | None = None
        self.server_latch: _Latch | None = None

    @property
    def outstanding(self) -> int:
        return len(self._pending)

    def sent(self, request: pb.Step) -> int:
        ticket = next(self._tickets)
        self._pending.append(_PendingStep(ticket, request.index, request))
        return ticket

    def answered(self, msg: pb.StepDecision) -> int:
        """Books a decision; returns the ticket of the step it answers."""
        if not self._pending:
            raise ProtocolError(f"decision for step {msg.index} but no step is waiting for one")
        pending = self._pending.popleft()
        if msg.index != pending.index:
            raise ProtocolError(
                f"decision for step {msg.index} where the answer to step {pending.index} was due")
        if msg.accepted:
            self.next_index = pending.index + 1
            self.accepted_steps.append(pending.request)
            self.accepted_scores.append(msg.score if msg.HasField("score") else None)
        if msg.stop and (self.latch is None or self.server_latch is None):
            reason = StopReason.from_proto(msg.reason)
            latch = _Latch(reason, msg.stop_index if msg.HasField("stop_index") else msg.index)
            self.server_latch = self.server_latch or latch
            self.latch = self.latch or latch
        return pending.ticket

    def latch_fail_closed(self, index: int) -> None:
        if self.latch is None:
            self.latch = _Latch(StopReason.FAIL_CLOSED, index)

    def forget_pending(self) -> None:
        """The stream these steps went out on is gone: they will never be answered (nor were
        they accepted, as far as this client knows)."""
        self._pending.clear()

    def clear_fail_closed(self) -> bool:
        """Drops a client-side fail-closed latch (the server's own stop, if any, remains)."""
        if self.latch is None or self.latch.reason != StopReason.FAIL_CLOSED:
            return False
        self.latch = self.server_latch
        return True


def replay_matches(recorded: float | None, replayed: float | None) -> bool:
    """Whether a replayed step's score reproduces the recorded one (same module, same prefix)."""
    if recorded is None or replayed is None:
        return recorded is None and replayed is None
    return math.isclose(recorded, replayed, rel_tol=1e-5, abs_tol=1e-6)


# Open/stream statuses after which a reconnect cannot help: the request itself is refused.
PERMANENT_CODES = frozenset({
    grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND,
    grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.PERMISSION_DENIED,
    grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.UNIMPLEMENTED,
})


def _rpc_error_code(error: grpc.RpcError) -> grpc.StatusCode:
    code = getattr(error, "code", None)
    return code() if callable(code) else grpc.StatusCode.UNKNOWN


def _rpc_error_details(error: grpc.RpcError) -> str:
    details = getattr(error, "details", None)
    return (details() if callable(details) else None) or str(error)


# --------------------------------------------------------------------------------------------
# One StopCheck stream
# --------------------------------------------------------------------------------------------

_HALF_CLOSE = object()


@dataclasses.dataclass(frozen=True)
class _StreamEnd:
    """The stream is over: `code` OK after the server closed it normally."""

    code: grpc.StatusCode
    details: str


class _StopCheckStream:
    """One StopCheck call: a request queue feeding gRPC, a reader thread filling a response queue.

    Knows nothing about steps or decisions, so a reconnect can open a fresh one and replay.
    """

    _ids = itertools.count()

    def __init__(self, stub: pb_grpc.PolicyStopStub, metadata: Sequence[tuple[str, str]] | None):
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._responses: queue.SimpleQueue = queue.SimpleQueue()
        self.ended = threading.Event()
        self.end: _StreamEnd | None = None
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
            end = _StreamEnd(grpc.StatusCode.OK, "")
        except grpc.RpcError as error:
            end = _StreamEnd(_rpc_error_code(error), _rpc_error_details(error))
        except Exception as error:  # noqa: BLE001 -- the reader must always report an end
            end = _StreamEnd(grpc.StatusCode.UNKNOWN, f"reader failed: {error!r}")
        self.end = end
        self._responses.put(end)
        self.ended.set()
        self._requests.put(_HALF_CLOSE)

    def send(self, request: pb.StopCheckRequest) -> None:
        self._requests.put(request)

    def get(self, timeout_s: float) -> pb.StopCheckResponse | _StreamEnd | None:
        """The next response or the stream's end; None if nothing arrived within timeout_s."""
        try:
            return self._responses.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    def half_close(self) -> None:
        self._requests.put(_HALF_CLOSE)

    def cancel(self) -> None:
        self._call.cancel()
        self._requests.put(_HALF_CLOSE)

    def join(self, timeout_s: float) -> bool:
        self._reader.join(timeout_s)
        return not self._reader.is_alive()


def _cancel_all(streams: list[_StopCheckStream]) -> None:
    for stream in list(streams):
        stream.cancel()


@dataclasses.dataclass
class _Reopen:
    """A reconnect in progress: the fresh stream, whether it is open, how much is replayed."""

    stream: _StopCheckStream
    progress_at: float
    opened: bool = False
    replayed: int = 0


# Breaks after which reopening the session may help.
RECONNECTABLE_CAUSES = frozenset({FailClosedCause.UNAVAILABLE, FailClosedCause.RPC_ERROR,
                                  FailClosedCause.STREAM_ENDED})
# First retry at once, then this initial backoff doubling up to the maximum (seconds).
DEFAULT_RECONNECT_BACKOFF_S = (0.05, 1.0)


# --------------------------------------------------------------------------------------------
# Session
# --------------------------------------------------------------------------------------------

class Session:
    """One episode's StopCheck stream. Use `StopCheckClient.open_session` to make one."""

    def __init__(self, stub: pb_grpc.PolicyStopStub, detector: str, episode_id: str,
                 labels: Mapping[str, str] | None, *, step_deadline_s: float,
                 open_deadline_s: float, metadata: Sequence[tuple[str, str]] | None,
                 reconnect: bool = False,
                 reconnect_backoff_s: tuple[float, float] = DEFAULT_RECONNECT_BACKOFF_S):
        self.detector_name = detector
        self.episode_id = episode_id
        self.labels = dict(labels or {})
        self.step_deadline_s = step_deadline_s
        self.open_deadline_s = open_deadline_s
        self.reconnect_enabled = reconnect
        self._stub = stub
        self._metadata = metadata
        self._ledger = StepLedger()
        self._lock = threading.Lock()  # one step at a time per session
        self._closed = False
        # Why the stream broke (cause, status, detail); every later step fails closed with it.
        self._broken: tuple[FailClosedCause, grpc.StatusCode | None, str] | None = None
        # Reconnect state: whether it can still help, the attempt in progress, the backoff.
        self._permanent = False
        self._reopen: _Reopen | None = None
        self._backoff_initial_s, self._backoff_max_s = reconnect_backoff_s
        self._backoff_s = self._backoff_initial_s
        self._next_attempt = 0.0
        self._resumed = False
        self.reconnects = 0
        self.reconnect_attempts = 0
        self.detector: DetectorInfo
        self.max_episode_steps: int
        self.idle_timeout_ms: int
        self._stream = self._open_stream(open_deadline_s)
        # A session dropped without close() still releases its streams and threads.
        self._streams: list[_StopCheckStream] = [self._stream]
        self._finalizer = weakref.finalize(self, _cancel_all, self._streams)

    # -- opening and reopening ------------------------------------------------------------------

    def _open_request(self) -> pb.StopCheckRequest:
        return pb.StopCheckRequest(open=pb.OpenSession(
            detector=self.detector_name, episode_id=self.episode_id, labels=self.labels))

    def _open_stream(self, open_deadline_s: float) -> _StopCheckStream:
        """Opens a stream and waits for `opened`; raises SessionOpenError on any failure."""
        stream = _StopCheckStream(self._stub, self._metadata)
        stream.send(self._open_request())
        response = stream.get(open_deadline_s)
        error: SessionOpenError | None = None
        if response is None:
            error = SessionOpenError(grpc.StatusCode.DEADLINE_EXCEEDED,
                                     f"no answer to open within {open_deadline_s} s",
                                     rpc="StopCheck")
        elif isinstance(response, _StreamEnd):
            code = response.code if response.code != grpc.StatusCode.OK else grpc.StatusCode.UNKNOWN
            error = SessionOpenError(code, response.details or "stream ended before opened",
                                     rpc="StopCheck")
        elif response.WhichOneof("kind") != "opened":
            error = SessionOpenError(grpc.StatusCode.INTERNAL,
                                     f"expected opened, got {response.WhichOneof('kind')}",
                                     rpc="StopCheck")
        if error is not None:
            stream.cancel()
            stream.join(1.0)
            raise error
        opened = response.opened
        self.detector = DetectorInfo.from_proto(opened.detector)
        self.max_episode_steps = opened.max_episode_steps
        self.idle_timeout_ms = opened.idle_timeout_ms
        return stream

    # -- state ----------------------------------------------------------------------------------

    @property
    def next_index(self) -> int:
        """The index the next auto-indexed step will carry."""
        return self._ledger.next_index

    @property
    def stopped(self) -> bool:
        return self._ledger.latch is not None

    @property
    def broken(self) -> bool:
        """The stream ended without the client closing it (every step now fails closed)."""
        return self._broken is not None or (self._stream.ended.is_set() and not self._closed)

    @property
    def stream_status(self) -> grpc.StatusCode | None:
        """The status the stream ended with; None while it is open."""
        end = self._stream.end
        return end.code if end else None

    @property
    def accepted_steps(self) -> int:
        return len(self._ledger.accepted_steps)

    @property
    def resumed(self) -> bool:
        """The session has reopened and replayed its stream at least once."""
        return self._resumed

    def resume(self) -> bool:
        """Explicitly lifts this client's own fail-closed stop; returns whether it did.

        A fail-closed stop (missed deadline, outage) is sticky like any other: decisions keep
        saying stop even once the server answers again. Only the caller can judge that it is safe
        to go on; this is how it says so. The stream must be live again (after a reconnect); a stop
        the server decided (threshold crossed, invalid input, ...) is never lifted, so `stopped`
        may stay True.
        """
        with self._lock:
            if self._closed or self.broken:
                return False
            return self._ledger.clear_fail_closed()

    def reconnect(self, timeout_s: float) -> bool:
        """Drives reconnect-and-replay for up to `timeout_s`; returns whether the stream is live.

        `step` does the same on its own, within each step's deadline; this is for a controller that
        would rather wait for the server than step while halted.
        """
        end = time.monotonic() + timeout_s
        with self._lock:
            if self._closed:
                return False
            self._book_stream_end()
            while self._broken is not None:
                if not self._can_reconnect() or time.monotonic() >= end:
                    return False
                wait = self._next_attempt - time.monotonic()
                if self._reopen is None and wait > 0:
                    time.sleep(min(wait, max(end - time.monotonic(), 0.0)))
                    continue
                self._reconnect_safely(min(end, time.monotonic() + self.step_deadline_s))
            return True

    # -- stepping -------------------------------------------------------------------------------

    def step(self, observation: Any, action: Any, index: int | None = None, *,
             deadline_s: float | None = None) -> Decision:
        """Sends one step and returns its decision within the deadline; never raises.

        `index` defaults to the index the server expects (it advances only on accepted steps).
        """
        started = time.monotonic()
        deadline = started + (self.step_deadline_s if deadline_s is None else deadline_s)
        with self._lock:
            return self._step_locked(observation, action, index, started, deadline)

    def _step_locked(self, observation: Any, action: Any, index: int | None, started: float,
                     deadline: float) -> Decision:
        def fail(cause: FailClosedCause, detail: str, at: int,
                 code: grpc.StatusCode | None = None) -> Decision:
            self._ledger.latch_fail_closed(at)
            return fail_closed_decision(at, cause, detail, self._ledger.latch, code,
                                        time.monotonic() - started)

        at = self._ledger.next_index if index is None else index
        if self._closed:
            return fail(FailClosedCause.SESSION_CLOSED, "step after close()", at)
        self._book_stream_end()
        if self._broken is not None and self._can_reconnect():
            self._reconnect_safely(deadline)
            at = self._ledger.next_index if index is None else index
        if self._broken is not None:
            cause, code, detail = self._broken
            return fail(cause, f"stream broken earlier: {detail}", at, code)
        try:
            request = pb.Step(index=at, observation=as_float_vector(observation),
                              action=as_float_vector(action))
        except (TypeError, ValueError) as error:
            return fail(FailClosedCause.INVALID_CLIENT_INPUT, f"cannot send step: {error}", at)

        if index is None and self._ledger.outstanding:
            # A late answer is still due (an earlier step missed its deadline); it decides whether
            # that step was accepted and so which index the server expects now.
            if not self._await(lambda: self._ledger.outstanding == 0, deadline):
                return self._failure_or_deadline(fail, at, "earlier step still unanswered")
            request.index = at = self._ledger.next_index

        ticket = self._ledger.sent(request)
        self._stream.send(pb.StopCheckRequest(step=request))
        answer: list[Decision] = []

        def on_decision(msg: pb.StepDecision, answered_ticket: int) -> None:
            if answered_ticket == ticket:
                answer.append(decision_from_proto(msg, self._ledger.latch,
                                                  time.monotonic() - started,
                                                  resumed=self._resumed))

        if self._await(lambda: bool(answer), deadline, on_decision):
            return answer[0]
        return self._failure_or_deadline(fail, at, "no decision within the step deadline")

    def _book_stream_end(self) -> None:
        if self._broken is None and self._stream.ended.is_set():
            # Book whatever arrived before the end, then record why the stream is gone.
            self._await(lambda: False, deadline=time.monotonic())

    def _failure_or_deadline(self, fail, at: int, deadline_detail: str) -> Decision:
        if self._broken is not None:
            cause, code, detail = self._broken
            return fail(cause, detail, at, code)
        return fail(FailClosedCause.DEADLINE_EXCEEDED,
                    f"{deadline_detail} ({self.step_deadline_s} s)", at,
                    grpc.StatusCode.DEADLINE_EXCEEDED)

    def _await(self, done, deadline: float, on_decision=None) -> bool:
        """Books responses until done() or the deadline or a broken stream; returns done()."""
        while not done():
            if self._broken is not None:
                return False
            response = self._stream.get(deadline - time.monotonic())
            if response is None:
                return done()
            if isinstance(response, _StreamEnd):
                self._mark_broken(response)
                return done()
            if response.WhichOneof("kind") != "decision":
                self._break(FailClosedCause.PROTOCOL_ERROR, None,
                            f"unexpected {response.WhichOneof('kind')} during the session")
                return False
            try:
                ticket = self._ledger.answered(response.decision)
            except (ProtocolError, ValueError) as error:
                self._break(FailClosedCause.PROTOCOL_ERROR, None, str(error))
                return False
            if on_decision is not None:
                on_decision(response.decision, ticket)
        return True

    def _mark_broken(self, end: _StreamEnd) -> None:
        if end.code == grpc.StatusCode.OK:
            self._break(FailClosedCause.STREAM_ENDED, end.code, "server ended the stream")
        elif end.code == grpc.StatusCode.UNAVAILABLE:
            self._break(FailClosedCause.UNAVAILABLE, end.code, f"UNAVAILABLE: {end.details}")
        else:
            self._break(FailClosedCause.RPC_ERROR, end.code, f"{end.code.name}: {end.details}")

    def _break(self, cause: FailClosedCause, code: grpc.StatusCode | None, detail: str) -> None:
        if self._broken is None:
            self._broken = (cause, code, detail)
            self._stream.cancel()
            # Steps in flight on the dead stream are never answered; a reconnect starts afresh.
            self._ledger.forget_pending()
            if cause not in RECONNECTABLE_CAUSES or code in PERMANENT_CODES:
                self._permanent = True

    # -- reconnect and replay -------------------------------------------------------------------

    def _can_reconnect(self) -> bool:
        return self.reconnect_enabled and not self._permanent and not self._closed

    def _reconnect_safely(self, deadline: float) -> None:
        """`_advance_reconnect`, but an unexpected error (a closed channel, ...) ends reconnecting
        for good instead of escaping from `step`, which never raises."""
        try:
            self._advance_reconnect(deadline)
        except Exception as error:  # noqa: BLE001
            if self._reopen is not None:
                self._reopen.stream.cancel()
                self._reopen = None
            self._permanent = True
            cause, code, detail = self._broken or (FailClosedCause.UNAVAILABLE, None, "")
            self._broken = (cause, code, f"{detail}; reconnecting failed: {error!r}")

    def _advance_reconnect(self, deadline: float) -> None:
        """Moves reconnection on (open, then replay) until it is done or `deadline` passes.

        Keeps its state across calls, so a reopen that needs longer than one step deadline goes
        on during the next step. On success the fresh stream replaces the broken one.
        """
        now = time.monotonic()
        if self._reopen is None:
            if now < self._next_attempt:
                return
            self.reconnect_attempts += 1
            self._reopen = _Reopen(_StopCheckStream(self._stub, self._metadata), now)
            self._streams.append(self._reopen.stream)
            self._reopen.stream.send(self._open_request())
        reopen = self._reopen
        steps = self._ledger.accepted_steps
        while True:
            if time.monotonic() - reopen.progress_at > self.open_deadline_s:
                self._reopen_failed(grpc.StatusCode.DEADLINE_EXCEEDED,
                                    f"no progress within {self.open_deadline_s} s")
                return
            response = reopen.stream.get(min(deadline, reopen.progress_at + self.open_deadline_s)
                                         - time.monotonic())
            if response is None:
                if time.monotonic() >= deadline:
                    return   # go on at the next step
                continue
            reopen.progress_at = time.monotonic()
            if isinstance(response, _StreamEnd):
                code = response.code if response.code != grpc.StatusCode.OK \
                    else grpc.StatusCode.UNKNOWN
                self._reopen_failed(code, response.details or "stream ended")
                return
            kind = response.WhichOneof("kind")
            if not reopen.opened:
                if kind != "opened":
                    self._reopen_failed(None, f"expected opened, got {kind}", protocol=True)
                    return
                info = DetectorInfo.from_proto(response.opened.detector)
                if info.module_sha256 != self.detector.module_sha256:
                    self._reopen_failed(None, f"the reopened detector has module sha256 "
                                        f"{info.module_sha256}, the session began with "
                                        f"{self.detector.module_sha256}", mismatch=True)
                    return
                reopen.opened = True
                for step in steps:
                    reopen.stream.send(pb.StopCheckRequest(step=step))
            elif kind != "decision":
                self._reopen_failed(None, f"unexpected {kind} during the replay", protocol=True)
                return
            else:
                msg, k = response.decision, reopen.replayed
                if k >= len(steps):
                    self._reopen_failed(None, "more replay answers than steps", protocol=True)
                    return
                replayed = msg.score if msg.HasField("score") else None
                if msg.index != steps[k].index or not msg.accepted or \
                        not replay_matches(self._ledger.accepted_scores[k], replayed):
                    self._reopen_failed(None, f"replayed step {steps[k].index} answered index "
                                        f"{msg.index}, accepted={msg.accepted}, score {replayed} "
                                        f"where {self._ledger.accepted_scores[k]} was recorded",
                                        mismatch=True)
                    return
                reopen.replayed += 1
            if reopen.opened and reopen.replayed == len(steps):
                self._resume_on(reopen.stream)
                return

    def _resume_on(self, stream: _StopCheckStream) -> None:
        old = self._stream
        self._streams.remove(old)
        old.cancel()
        self._stream = stream
        self._reopen = None
        self._broken = None
        self._resumed = True
        self.reconnects += 1
        self._backoff_s = self._backoff_initial_s
        self._next_attempt = 0.0

    def _reopen_failed(self, code: grpc.StatusCode | None, detail: str, *,
                       protocol: bool = False, mismatch: bool = False) -> None:
        reopen, self._reopen = self._reopen, None
        if reopen is not None:
            reopen.stream.cancel()
            self._streams.remove(reopen.stream)
        cause, old_code, old_detail = self._broken or (FailClosedCause.UNAVAILABLE, None,
                                                       "stream broken")
        old_detail = old_detail.split(" (reconnect attempt")[0]
        what = f"{code.name}: {detail}" if code is not None else detail
        if mismatch:
            self._broken = (FailClosedCause.REPLAY_MISMATCH, None, f"{old_detail}; replay: {what}")
        elif protocol:
            self._broken = (FailClosedCause.PROTOCOL_ERROR, None, f"{old_detail}; reopen: {what}")
        else:
            self._broken = (cause, old_code, f"{old_detail} (reconnect attempt "
                            f"{self.reconnect_attempts} failed: {what})")
        if mismatch or protocol or code in PERMANENT_CODES:
            self._permanent = True
            return
        self._next_attempt = time.monotonic() + self._backoff_s
        self._backoff_s = min(self._backoff_s * 2, self._backoff_max_s)

    # -- closing --------------------------------------------------------------------------------

    def close(self, timeout_s: float = 2.0) -> grpc.StatusCode | None:
        """Half-closes the stream, waits (bounded) for the server to end it, joins the reader.

        Returns the status the stream ended with (OK after a clean close).
        """
        with self._lock:
            if not self._closed:
                self._closed = True
                if self._reopen is not None:
                    self._reopen.stream.cancel()
                    self._reopen.stream.join(timeout_s)
                    self._reopen = None
                self._stream.half_close()
                if not self._stream.join(timeout_s):
                    self._stream.cancel()
                    self._stream.join(timeout_s)
                self._finalizer.detach()
        return self.stream_status

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Client
# --------------------------------------------------------------------------------------------

# The channel's own reconnect backoff (gRPC's default grows to 120 s): a monitor whose server came
# back must notice within about a second. gRPC reads `min_reconnect_backoff_ms` as the time a
# connection attempt gets to finish its handshake (not as a backoff): a loaded server or host can
# take well over 100 ms to send its SETTINGS frame, so it gets the open deadline's 5 s. Options
# passed by the caller win.
DEFAULT_CHANNEL_OPTIONS = (
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 1000),
    ("grpc.min_reconnect_backoff_ms", 5000),
)


def read_pem(value: bytes | str | os.PathLike | None) -> bytes | None:
    """PEM bytes as given, or read from a path."""
    if value is None or isinstance(value, bytes):
        return value
    with open(value, "rb") as f:
        return f.read()


class StopCheckClient:
    """A channel to one policystop server.

    Security (SECURITY.md): `token` sends `authorization: Bearer <token>` with every call;
    `root_certificates` (PEM bytes or a path; `tls=True` alone uses the system roots) makes the
    channel TLS; `certificate_chain` + `private_key` add a client certificate for mutual TLS.
    """

    def __init__(self, target: str, *, step_deadline_s: float = 0.1, open_deadline_s: float = 5.0,
                 metadata: Sequence[tuple[str, str]] | None = None,
                 channel_options: Sequence[tuple[str, Any]] | None = None,
                 token: str | None = None, tls: bool = False,
                 root_certificates: bytes | str | os.PathLike | None = None,
                 certificate_chain: bytes | str | os.PathLike | None = None,
                 private_key: bytes | str | os.PathLike | None = None,
                 reconnect: bool = False,
                 reconnect_backoff_s: tuple[float, float] = DEFAULT_RECONNECT_BACKOFF_S):
        if not (step_deadline_s > 0 and math.isfinite(step_deadline_s)):
            raise ValueError(f"step_deadline_s must be a positive number, got {step_deadline_s}")
        if (certificate_chain is None) != (private_key is None):
            raise ValueError("a client certificate needs both certificate_chain and private_key")
        self.target = target
        self.step_deadline_s = step_deadline_s
        self.open_deadline_s = open_deadline_s
        self.reconnect = reconnect
        self.reconnect_backoff_s = reconnect_backoff_s
        metadata = list(metadata or ())
        if token is not None:
            metadata.append(("authorization", f"Bearer {token}"))
        self._metadata = tuple(metadata) if metadata else None
        given = {name for name, _ in channel_options or ()}
        options = [*(o for o in DEFAULT_CHANNEL_OPTIONS if o[0] not in given),
                   *(channel_options or ())]
        if tls or root_certificates is not None or certificate_chain is not None:
            credentials = grpc.ssl_channel_credentials(
                root_certificates=read_pem(root_certificates),
                private_key=read_pem(private_key), certificate_chain=read_pem(certificate_chain))
            self._channel = grpc.secure_channel(target, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = pb_grpc.PolicyStopStub(self._channel)
        self._sessions: weakref.WeakSet[Session] = weakref.WeakSet()

    def open_session(self, detector: str, episode_id: str,
                     labels: Mapping[str, str] | None = None, *,
                     step_deadline_s: float | None = None,
                     reconnect: bool | None = None) -> Session:
        """Opens a StopCheck session; raises SessionOpenError (with `.code`) if refused.

        `reconnect` (default: the client's) makes the session reopen and replay itself after its
        stream breaks (see the module docstring); the halt it answered meanwhile stays sticky
        until `Session.resume()`.
        """
        session = Session(self._stub, detector, episode_id, labels,
                          step_deadline_s=step_deadline_s or self.step_deadline_s,
                          open_deadline_s=self.open_deadline_s, metadata=self._metadata,
                          reconnect=self.reconnect if reconnect is None else reconnect,
                          reconnect_backoff_s=self.reconnect_backoff_s)
        self._sessions.add(session)
        return session

    def score_episodes(self, detector: str, episodes: Iterable[Any],
                       timeout_s: float = 30.0) -> list[EpisodeScores]:
        """Scores whole episodes: (obs [T,Do], act [T,Da]) pairs or objects with .state/.action.

        Episode ids are the objects' `episode_id` attribute where they have one, else their
        position. Raises PolicyStopError (INVALID_ARGUMENT, NOT_FOUND, ...).
        """
        protos = []
        for position, episode in enumerate(episodes):
            obs, act = episode_arrays(episode)
            episode_id = str(getattr(episode, "episode_id", position))
            protos.append(episode_to_proto(episode_id, obs, act))
        request = pb.ScoreEpisodesRequest(detector=detector, episodes=protos)
        response = self._unary("ScoreEpisodes", request, timeout_s)
        by_id = {e.episode_id: e for e in response.episodes}
        if len(by_id) != len(protos) or any(p.episode_id not in by_id for p in protos):
            raise PolicyStopError(grpc.StatusCode.INTERNAL,
                                  "response episodes do not match the request", rpc="ScoreEpisodes")
        results = []
        for proto in protos:
            scored = by_id[proto.episode_id]
            results.append(EpisodeScores(
                episode_id=proto.episode_id, scores=np.asarray(scored.scores, dtype=np.float32),
                stop_index=scored.stop_index if scored.HasField("stop_index") else None))
        return results

    def list_detectors(self, timeout_s: float = 5.0) -> list[DetectorInfo]:
        response = self._unary("ListDetectors", pb.ListDetectorsRequest(), timeout_s)
        return [DetectorInfo.from_proto(d) for d in response.detectors]

    def get_detector(self, name: str, timeout_s: float = 5.0) -> DetectorInfo:
        return DetectorInfo.from_proto(
            self._unary("GetDetector", pb.GetDetectorRequest(name=name), timeout_s))

    def _unary(self, rpc: str, request: Any, timeout_s: float) -> Any:
        try:
            return getattr(self._stub, rpc)(request, timeout=timeout_s, metadata=self._metadata)
        except grpc.RpcError as error:
            raise PolicyStopError.from_rpc_error(error, rpc) from None

    def close(self) -> None:
        """Closes every open session, then the channel."""
        for session in list(self._sessions):
            session.close()
        self._channel.close()

    def __enter__(self) -> "StopCheckClient":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

"""High-level client of the policystop server (proto/policystop/v1/policystop.proto).

A controller opens one `Session` per episode and calls `Session.step(obs, action)` every control
step. The session is **fail-closed**: whatever goes wrong between the controller and the server (a
missed step deadline, an unavailable server, a broken stream, any gRPC error) is answered with a
STOP `Decision` marked `fail_closed=True`; `step` never raises. Once a session has said STOP, every
later decision of that session says STOP too (the server's sticky stop, extended to the client's
own fail-closed stops).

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


@dataclasses.dataclass(frozen=True)
class CalibrationInfo:
    method: str
    alpha: float
    n_episodes: int
    source: str
    thresholds: tuple[float, ...]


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
                                          source=c.source, thresholds=tuple(c.thresholds))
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
                        client_latency_s: float) -> Decision:
    """A server decision, made sticky with respect to an earlier client-side (fail-closed) stop.

    The server's own stops are sticky in its answers already; a fail-closed stop is one the server
    knows nothing of, so the client reports it as the session's first stop from then on.
    """
    reason = StopReason.from_proto(msg.reason)
    stop_index = msg.stop_index if msg.HasField("stop_index") else None
    stop = msg.stop
    if latch is not None and latch.reason == StopReason.FAIL_CLOSED:
        stop, reason, stop_index = True, latch.reason, latch.index
    return Decision(index=msg.index, stop=stop, score=msg.score if msg.HasField("score") else None,
                    threshold=msg.threshold, reason=reason, stop_index=stop_index,
                    accepted=msg.accepted, detail=msg.detail,
                    server_latency_us=msg.server_latency_us, client_latency_s=client_latency_s)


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
        # Accepted steps in order; what a reconnect would replay on a fresh stream.
        self.accepted_steps: list[pb.Step] = []
        self.latch: _Latch | None = None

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
        if msg.stop and self.latch is None:
            reason = StopReason.from_proto(msg.reason)
            self.latch = _Latch(reason, msg.stop_index if msg.HasField("stop_index") else msg.index)
        return pending.ticket

    def latch_fail_closed(self, index: int) -> None:
        if self.latch is None:
            self.latch = _Latch(StopReason.FAIL_CLOSED, index)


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


# --------------------------------------------------------------------------------------------
# Session
# --------------------------------------------------------------------------------------------

class Session:
    """One episode's StopCheck stream. Use `StopCheckClient.open_session` to make one."""

    def __init__(self, stub: pb_grpc.PolicyStopStub, detector: str, episode_id: str,
                 labels: Mapping[str, str] | None, *, step_deadline_s: float,
                 open_deadline_s: float, metadata: Sequence[tuple[str, str]] | None):
        self.detector_name = detector
        self.episode_id = episode_id
        self.labels = dict(labels or {})
        self.step_deadline_s = step_deadline_s
        self._stub = stub
        self._metadata = metadata
        self._ledger = StepLedger()
        self._lock = threading.Lock()  # one step at a time per session
        self._closed = False
        # Why the stream broke (cause, status, detail); every later step fails closed with it.
        self._broken: tuple[FailClosedCause, grpc.StatusCode | None, str] | None = None
        self.detector: DetectorInfo
        self.max_episode_steps: int
        self.idle_timeout_ms: int
        self._stream = self._open_stream(open_deadline_s)
        # A session dropped without close() still releases its stream and threads.
        self._finalizer = weakref.finalize(self, _StopCheckStream.cancel, self._stream)

    # -- opening (and, in a later issue, reopening) ---------------------------------------------

    def _open_stream(self, open_deadline_s: float) -> _StopCheckStream:
        """Opens a stream and waits for `opened`; raises SessionOpenError on any failure.

        A reconnect would call this again and then replay `self._ledger.accepted_steps`.
        """
        stream = _StopCheckStream(self._stub, self._metadata)
        stream.send(pb.StopCheckRequest(open=pb.OpenSession(
            detector=self.detector_name, episode_id=self.episode_id, labels=self.labels)))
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
        if self._broken is None and self._stream.ended.is_set():
            # Book whatever arrived before the end, then record why the stream is gone.
            self._await(lambda: False, deadline=time.monotonic())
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
                                                  time.monotonic() - started))

        if self._await(lambda: bool(answer), deadline, on_decision):
            return answer[0]
        return self._failure_or_deadline(fail, at, "no decision within the step deadline")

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
        # Hook for a later reconnect-and-replay: today a broken stream stays broken.
        if self._broken is None:
            self._broken = (cause, code, detail)
            self._stream.cancel()

    # -- closing --------------------------------------------------------------------------------

    def close(self, timeout_s: float = 2.0) -> grpc.StatusCode | None:
        """Half-closes the stream, waits (bounded) for the server to end it, joins the reader.

        Returns the status the stream ended with (OK after a clean close).
        """
        with self._lock:
            if not self._closed:
                self._closed = True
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

class StopCheckClient:
    """A channel to one policystop server."""

    def __init__(self, target: str, *, step_deadline_s: float = 0.1, open_deadline_s: float = 5.0,
                 metadata: Sequence[tuple[str, str]] | None = None,
                 channel_options: Sequence[tuple[str, Any]] | None = None):
        if not (step_deadline_s > 0 and math.isfinite(step_deadline_s)):
            raise ValueError(f"step_deadline_s must be a positive number, got {step_deadline_s}")
        self.target = target
        self.step_deadline_s = step_deadline_s
        self.open_deadline_s = open_deadline_s
        self._metadata = tuple(metadata) if metadata else None
        self._channel = grpc.insecure_channel(target, options=list(channel_options or ()))
        self._stub = pb_grpc.PolicyStopStub(self._channel)
        self._sessions: weakref.WeakSet[Session] = weakref.WeakSet()

    def open_session(self, detector: str, episode_id: str,
                     labels: Mapping[str, str] | None = None, *,
                     step_deadline_s: float | None = None) -> Session:
        """Opens a StopCheck session; raises SessionOpenError (with `.code`) if refused."""
        session = Session(self._stub, detector, episode_id, labels,
                          step_deadline_s=step_deadline_s or self.step_deadline_s,
                          open_deadline_s=self.open_deadline_s, metadata=self._metadata)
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

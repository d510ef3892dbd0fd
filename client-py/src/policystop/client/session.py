"""One episode's StopCheck session: opening it, stepping it within each step's deadline, failing
closed, and closing it.

`step` never raises: whatever goes wrong between the controller and the server is answered with a
STOP marked `fail_closed`, and once the session has said stop every later decision says stop too,
because a controller that gets no decision must not go on. One step runs at a time per session.
"""

from __future__ import annotations

import threading
import time
import weakref
from collections.abc import Mapping, Sequence
from typing import Any

import grpc

from policystop.client.errors import ProtocolError, SessionOpenError
from policystop.client.ledger import StepLedger
from policystop.client.reconnect import (DEFAULT_RECONNECT_BACKOFF_S, PERMANENT_CODES,
                                         RECONNECTABLE_CAUSES, Reconnector, ReopenFailure)
from policystop.client.stream import StopCheckStream, StreamEnd, cancel_all
from policystop.client.values import (Decision, DetectorInfo, FailClosedCause, as_float_vector,
                                      decision_from_proto, fail_closed_decision)
from policystop.v1 import policystop_pb2 as pb
from policystop.v1 import policystop_pb2_grpc as pb_grpc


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
        # Whether a reconnect can still help.
        self._permanent = False
        self._resumed = False
        self.reconnects = 0
        self.detector: DetectorInfo
        self.max_episode_steps: int
        self.idle_timeout_ms: int
        # Every live stream of the session (the current one and a reopen in progress).
        self._streams: list[StopCheckStream] = []
        self._reconnector = Reconnector(stub, metadata, open_deadline_s=open_deadline_s,
                                        backoff_s=reconnect_backoff_s, streams=self._streams)
        self._stream = self._open_stream(open_deadline_s)
        self._streams.append(self._stream)
        # A session dropped without close() still releases its streams and threads.
        self._finalizer = weakref.finalize(self, cancel_all, self._streams)

    # -- opening and reopening ------------------------------------------------------------------

    def _open_request(self) -> pb.StopCheckRequest:
        return pb.StopCheckRequest(open=pb.OpenSession(
            detector=self.detector_name, episode_id=self.episode_id, labels=self.labels))

    def _open_stream(self, open_deadline_s: float) -> StopCheckStream:
        """Opens a stream and waits for `opened`; raises SessionOpenError on any failure."""
        stream = StopCheckStream(self._stub, self._metadata)
        stream.send(self._open_request())
        response = stream.get(open_deadline_s)
        error: SessionOpenError | None = None
        if response is None:
            error = SessionOpenError(grpc.StatusCode.DEADLINE_EXCEEDED,
                                     f"no answer to open within {open_deadline_s} s",
                                     rpc="StopCheck")
        elif isinstance(response, StreamEnd):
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
    def replica(self) -> str | None:
        """The server replica holding the session's current stream (after a reconnect through a
        balancer, the one it resumed on); None from a server that names none."""
        return self._stream.replica()

    @property
    def accepted_steps(self) -> int:
        return len(self._ledger.accepted_steps)

    @property
    def resumed(self) -> bool:
        """The session has reopened and replayed its stream at least once."""
        return self._resumed

    @property
    def reconnect_attempts(self) -> int:
        """Reopens started so far, whether they succeeded or not."""
        return self._reconnector.attempts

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
                wait = self._reconnector.backoff_left_s()
                if wait > 0:
                    time.sleep(min(wait, max(end - time.monotonic(), 0.0)))
                    continue
                self._reconnect_safely(min(end, time.monotonic() + self.step_deadline_s))
            return True

    # -- stepping -------------------------------------------------------------------------------

    def step(self, observation: Any, action: Any, index: int | None = None, *,
             deadline_s: float | None = None, planned_actions: Any = None,
             sensors: Any = None) -> Decision:
        """Sends one step and returns its decision within the deadline; never raises.

        `index` defaults to the index the server expects (it advances only on accepted steps).
        `planned_actions` is the policy's planned chunk at this step, [plan_steps, act_dim] (its
        first row the action about to be executed), sent flattened: a detector whose
        `detector.plan_steps` > 0 refuses a step without it (MISSING_INPUT), any other ignores it.
        `sensors` are the monitor's own sensor readings taken with this observation, one per name
        of `detector.sensors` and in that order: a detector that declares sensors refuses a step
        without them (MISSING_INPUT), any other ignores them. The replay after a reconnect resends
        each accepted step's plan and sensors.
        """
        started = time.monotonic()
        deadline = started + (self.step_deadline_s if deadline_s is None else deadline_s)
        with self._lock:
            return self._step_locked(observation, action, planned_actions, sensors, index,
                                     started, deadline)

    def _step_locked(self, observation: Any, action: Any, planned_actions: Any, sensors: Any,
                     index: int | None, started: float, deadline: float) -> Decision:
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
            if planned_actions is not None:
                request.planned_actions.extend(as_float_vector(planned_actions))
            if sensors is not None:
                request.sensors.extend(as_float_vector(sensors))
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
            if isinstance(response, StreamEnd):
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

    def _mark_broken(self, end: StreamEnd) -> None:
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
            self._reconnector.cancel()
            self._permanent = True
            cause, code, detail = self._broken or (FailClosedCause.UNAVAILABLE, None, "")
            self._broken = (cause, code, f"{detail}; reconnecting failed: {error!r}")

    def _advance_reconnect(self, deadline: float) -> None:
        """Moves reconnection on until it is done or `deadline` passes; on success the fresh
        stream replaces the broken one."""
        outcome = self._reconnector.advance(deadline, self._open_request, self._ledger,
                                            self.detector.module_sha256)
        if isinstance(outcome, ReopenFailure):
            self._reopen_failed(outcome)
        elif outcome is not None:
            self._resume_on(outcome)

    def _resume_on(self, stream: StopCheckStream) -> None:
        old = self._stream
        self._streams.remove(old)
        old.cancel()
        self._stream = stream
        self._broken = None
        self._resumed = True
        self.reconnects += 1

    def _reopen_failed(self, failure: ReopenFailure) -> None:
        cause, old_code, old_detail = self._broken or (FailClosedCause.UNAVAILABLE, None,
                                                       "stream broken")
        old_detail = old_detail.split(" (reconnect attempt")[0]
        what = (f"{failure.code.name}: {failure.detail}" if failure.code is not None
                else failure.detail)
        if failure.mismatch:
            self._broken = (FailClosedCause.REPLAY_MISMATCH, None, f"{old_detail}; replay: {what}")
        elif failure.protocol:
            self._broken = (FailClosedCause.PROTOCOL_ERROR, None, f"{old_detail}; reopen: {what}")
        else:
            self._broken = (cause, old_code, f"{old_detail} (reconnect attempt "
                            f"{self.reconnect_attempts} failed: {what})")
        if failure.final:
            self._permanent = True

    # -- closing --------------------------------------------------------------------------------

    def close(self, timeout_s: float = 2.0) -> grpc.StatusCode | None:
        """Half-closes the stream, waits (bounded) for the server to end it, joins the reader.

        Returns the status the stream ended with (OK after a clean close).
        """
        with self._lock:
            if not self._closed:
                self._closed = True
                reopening = self._reconnector.cancel()
                if reopening is not None:
                    reopening.join(timeout_s)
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

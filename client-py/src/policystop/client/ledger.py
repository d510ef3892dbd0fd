"""The step ledger and the replay check: the bookkeeping that matches the server's answers to the
steps sent, and that lets a reconnect replay the accepted steps and tell whether the replay
reproduced them.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import math

from policystop.client.errors import ProtocolError
from policystop.client.values import Latch, StopReason
from policystop.v1 import policystop_pb2 as pb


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
        self.latch: Latch | None = None
        self.server_latch: Latch | None = None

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
            latch = Latch(reason, msg.stop_index if msg.HasField("stop_index") else msg.index)
            self.server_latch = self.server_latch or latch
            self.latch = self.latch or latch
        return pending.ticket

    def latch_fail_closed(self, index: int) -> None:
        if self.latch is None:
            self.latch = Latch(StopReason.FAIL_CLOSED, index)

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

"""Pure reconnect logic, no server: which latch survives a resumption, what resume() may lift,
what a replay must reproduce. The end-to-end behaviour is in tests/test_faults.py."""

from __future__ import annotations

import math

import pytest

from policystop.client import StopReason
from policystop.client.ledger import StepLedger, replay_matches
from policystop.client.values import decision_from_proto
from policystop.v1 import policystop_pb2 as pb


def step(index: int) -> pb.Step:
    return pb.Step(index=index, observation=[0.0], action=[0.0])


def answer(index: int, *, accepted: bool = True, stop: bool = False,
           reason: int = pb.STOP_REASON_UNSPECIFIED, stop_index: int | None = None,
           score: float | None = 1.0) -> pb.StepDecision:
    msg = pb.StepDecision(index=index, threshold=2.0, stop=stop, reason=reason, accepted=accepted)
    if score is not None:
        msg.score = score
    if stop_index is not None:
        msg.stop_index = stop_index
    return msg


def test_ledger_records_scores_of_accepted_steps_for_the_replay():
    ledger = StepLedger()
    for i, score in enumerate([0.5, None]):
        ledger.sent(step(i))
        ledger.answered(answer(i, score=score))
    ledger.sent(step(2))
    ledger.answered(answer(2, accepted=False, stop=True, stop_index=2, score=None,
                           reason=pb.STOP_REASON_INVALID_SHAPE))
    assert [s.index for s in ledger.accepted_steps] == [0, 1]
    assert ledger.accepted_scores == [0.5, None]
    assert ledger.server_latch == ledger.latch
    assert ledger.latch.reason == StopReason.INVALID_SHAPE


def test_the_replay_resends_each_accepted_steps_plan_and_sensors():
    ledger = StepLedger()
    planned = pb.Step(index=0, observation=[0.0], action=[0.5], planned_actions=[0.5, 0.6, 0.7],
                      sensors=[1.5, 2.5])
    ledger.sent(planned)
    ledger.answered(answer(0))
    ledger.sent(pb.Step(index=1, observation=[0.0], action=[0.5], planned_actions=[9.0],
                        sensors=[9.0]))
    ledger.answered(answer(1, accepted=False, stop=True, stop_index=1, score=None,
                           reason=pb.STOP_REASON_INVALID_SHAPE))
    assert ledger.accepted_steps == [planned]
    assert list(ledger.accepted_steps[0].planned_actions) == pytest.approx([0.5, 0.6, 0.7])
    assert list(ledger.accepted_steps[0].sensors) == pytest.approx([1.5, 2.5])


def test_a_rejection_latched_on_the_old_stream_holds_on_the_resumed_one():
    """The replay sends accepted steps only: the new server never saw the rejected step, so the
    client keeps that stop itself."""
    ledger = StepLedger()
    ledger.sent(step(0))
    ledger.answered(answer(0, accepted=False, stop=True, stop_index=0, score=None,
                           reason=pb.STOP_REASON_NON_FINITE_INPUT))
    fresh = answer(0)   # the new server: no stop
    # On the original stream the server's own answers carry its sticky stop; the client relays.
    assert not decision_from_proto(fresh, ledger.latch, 0.0).stop
    d = decision_from_proto(fresh, ledger.latch, 0.0, resumed=True)
    assert d.stop and d.reason == StopReason.NON_FINITE_INPUT and d.stop_index == 0 and d.resumed


def test_resume_lifts_only_the_clients_own_fail_closed_stop():
    ledger = StepLedger()
    ledger.latch_fail_closed(3)
    assert ledger.clear_fail_closed() and ledger.latch is None
    assert not ledger.clear_fail_closed(), "nothing left to lift"

    # A server stop after the fail-closed one remains once the fail-closed one is lifted.
    ledger = StepLedger()
    ledger.latch_fail_closed(3)
    ledger.sent(step(3))
    ledger.answered(answer(3, stop=True, stop_index=3, reason=pb.STOP_REASON_THRESHOLD_CROSSED))
    assert ledger.latch.reason == StopReason.FAIL_CLOSED
    assert ledger.clear_fail_closed()
    assert ledger.latch.reason == StopReason.THRESHOLD_CROSSED and ledger.latch.index == 3

    # A server stop first: never lifted.
    ledger = StepLedger()
    ledger.sent(step(0))
    ledger.answered(answer(0, stop=True, stop_index=0, reason=pb.STOP_REASON_THRESHOLD_CROSSED))
    ledger.latch_fail_closed(1)
    assert not ledger.clear_fail_closed()
    assert ledger.latch.reason == StopReason.THRESHOLD_CROSSED


def test_forget_pending_drops_steps_of_a_dead_stream():
    ledger = StepLedger()
    ledger.sent(step(0))
    assert ledger.outstanding == 1
    ledger.forget_pending()
    assert ledger.outstanding == 0 and ledger.next_index == 0


def test_replay_must_reproduce_the_recorded_scores():
    assert replay_matches(1.25, 1.25)
    assert replay_matches(1.25, 1.25 * (1 + 1e-7))
    assert not replay_matches(1.25, 1.26)
    assert replay_matches(None, None)
    assert not replay_matches(None, 0.0) and not replay_matches(0.0, None)
    assert not replay_matches(1.0, math.nan)

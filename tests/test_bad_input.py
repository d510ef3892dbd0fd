"""Every bad-input case of docs/server.md, end to end: in-band rejections keep the session usable;
where the stream cannot go on, the precise status code."""

from __future__ import annotations

import math
import time

import grpc
import numpy as np
import pytest

from tests.fixtures import make_bundles as mb
from tests.servers import IDLE_TIMEOUT_MS, MAX_MESSAGE_BYTES
from policystop.client import (FailClosedCause, PolicyStopError, SessionOpenError,
                               StopCheckClient, StopReason)
from policystop.v1 import policystop_pb2 as pb
from policystop.v1 import policystop_pb2_grpc as pb_grpc

# Just over the server's message limit once serialised (4 bytes per packed float).
OVERSIZED_FLOATS = MAX_MESSAGE_BYTES // 4 + 1024


@pytest.fixture
def episode(fixtures):
    return mb.normal_episode(fixtures.statistics, seed=60, length=10)


def assert_rejected(decision, reason: StopReason, index: int):
    assert not decision.accepted and decision.stop and not decision.fail_closed, decision
    assert decision.reason == reason and decision.index == index
    assert decision.score is None and decision.detail, decision
    assert decision.stop_index == index


def assert_accepted_after_rejection(decision, reason: StopReason, index: int, stop_index: int):
    """The next correct step is scored; the first stop stays latched (sticky)."""
    assert decision.accepted and not decision.fail_closed, decision
    assert decision.index == index and decision.score is not None and math.isfinite(decision.score)
    assert decision.stop and decision.reason == reason and decision.stop_index == stop_index


# ----------------------------------------------------------------------------------------------
# In band: accepted=false, stop=true, reason, detail; the session stays usable
# ----------------------------------------------------------------------------------------------

BAD_STEPS = {
    "observation_too_short": (lambda o, a: (o[:-1], a), StopReason.INVALID_SHAPE),
    "observation_too_long": (lambda o, a: (np.append(o, 0.0), a), StopReason.INVALID_SHAPE),
    "action_too_short": (lambda o, a: (o, a[:-1]), StopReason.INVALID_SHAPE),
    "action_empty": (lambda o, a: (o, a[:0]), StopReason.INVALID_SHAPE),
    "observation_nan": (lambda o, a: (np.where(np.arange(o.size) == 2, np.nan, o), a),
                        StopReason.NON_FINITE_INPUT),
    "observation_inf": (lambda o, a: (np.where(np.arange(o.size) == 0, np.inf, o), a),
                        StopReason.NON_FINITE_INPUT),
    "action_minus_inf": (lambda o, a: (o, np.where(np.arange(a.size) == 1, -np.inf, a)),
                         StopReason.NON_FINITE_INPUT),
}


@pytest.mark.parametrize("case", BAD_STEPS)
def test_malformed_step_rejected_in_band_then_session_usable(client, episode, episode_id, case):
    obs, act = episode
    corrupt, reason = BAD_STEPS[case]
    with client.open_session(mb.RUNMAX, episode_id) as session:
        assert session.step(obs[0], act[0]).accepted
        bad_obs, bad_act = corrupt(obs[1], act[1])
        assert_rejected(session.step(bad_obs, bad_act), reason, index=1)
        # The rejection left the expected index at 1: the corrected step is accepted as step 1.
        assert session.next_index == 1
        assert_accepted_after_rejection(session.step(obs[1], act[1]), reason, 1, stop_index=1)
        assert_accepted_after_rejection(session.step(obs[2], act[2]), reason, 2, stop_index=1)


def test_repeated_index_is_out_of_order(client, episode, episode_id):
    obs, act = episode
    with client.open_session(mb.RUNMAX, episode_id) as session:
        assert session.step(obs[0], act[0]).accepted
        assert session.step(obs[1], act[1]).accepted
        assert_rejected(session.step(obs[1], act[1], index=1), StopReason.STEP_OUT_OF_ORDER, 1)
        assert_accepted_after_rejection(session.step(obs[2], act[2]),
                                        StopReason.STEP_OUT_OF_ORDER, 2, stop_index=1)


def test_skipped_index_is_out_of_order(client, episode, episode_id):
    obs, act = episode
    with client.open_session(mb.RUNMAX, episode_id) as session:
        assert session.step(obs[0], act[0]).accepted
        assert_rejected(session.step(obs[2], act[2], index=2), StopReason.STEP_OUT_OF_ORDER, 2)
        assert_accepted_after_rejection(session.step(obs[1], act[1]),
                                        StopReason.STEP_OUT_OF_ORDER, 1, stop_index=2)


def test_backwards_index_is_out_of_order(client, episode, episode_id):
    obs, act = episode
    with client.open_session(mb.RUNMAX, episode_id) as session:
        for t in range(3):
            assert session.step(obs[t], act[t]).accepted
        assert_rejected(session.step(obs[0], act[0], index=0), StopReason.STEP_OUT_OF_ORDER, 0)
        assert_accepted_after_rejection(session.step(obs[3], act[3]),
                                        StopReason.STEP_OUT_OF_ORDER, 3, stop_index=0)


def test_rejected_step_leaves_scores_unchanged(client, fixtures, episode, episode_id):
    """A rejected step is not buffered: later scores equal those of the episode without it."""
    obs, act = episode
    expected = mb.reference_scores(fixtures.bundle(mb.RUNMAX), obs[:4], act[:4])
    with client.open_session(mb.RUNMAX, episode_id) as session:
        scores = [session.step(obs[0], act[0]).score]
        assert not session.step(obs[1] * np.nan, act[1]).accepted
        assert not session.step(obs[1][:3], act[1]).accepted
        scores += [session.step(obs[t], act[t]).score for t in range(1, 4)]
    np.testing.assert_allclose(scores, expected, rtol=1e-5, atol=1e-5)


def test_horizon_exceeded(limits_server, fixtures, episode, episode_id):
    obs, act = episode
    with StopCheckClient(limits_server.target, step_deadline_s=5.0) as client:
        with client.open_session(mb.RUNMAX, episode_id) as session:
            assert session.max_episode_steps == 5
            for t in range(5):
                decision = session.step(obs[t], act[t])
                assert decision.accepted and not decision.stop, decision
            assert_rejected(session.step(obs[5], act[5]), StopReason.HORIZON_EXCEEDED, 5)
            # Still answered (in band) and still rejected: the horizon does not move.
            assert_rejected(session.step(obs[6], act[6]), StopReason.HORIZON_EXCEEDED, 5)


def test_detector_failure_on_non_finite_score(client, fixtures, episode, episode_id):
    obs, act = episode
    blown = obs[1].copy()
    blown[0] = mb.FRAGILE_OVERFLOW_OBS   # finite input, +inf score (see fixture-fragile)
    with client.open_session(mb.FRAGILE, episode_id) as session:
        assert session.step(obs[0], act[0]).accepted
        failed = session.step(blown, act[1])
        assert failed.accepted and failed.stop and failed.score is None, failed
        assert failed.reason == StopReason.DETECTOR_FAILURE and failed.stop_index == 1
        later = session.step(obs[2], act[2])
        assert later.index == 2 and later.stop and later.reason == StopReason.DETECTOR_FAILURE


# ----------------------------------------------------------------------------------------------
# The stream cannot go on: a precise status
# ----------------------------------------------------------------------------------------------

def raw_stopcheck_status(target: str, requests: list[pb.StopCheckRequest]) -> grpc.StatusCode:
    """Sends requests on a raw StopCheck stream; the status the server ends it with."""
    with grpc.insecure_channel(target) as channel:
        call = pb_grpc.PolicyStopStub(channel).StopCheck(iter(requests), timeout=10)
        try:
            for _ in call:
                pass
        except grpc.RpcError as error:
            return error.code()
    return grpc.StatusCode.OK


def test_step_before_open_is_failed_precondition(server):
    step = pb.StopCheckRequest(step=pb.Step(index=0, observation=[0.0] * 6, action=[0.0] * 2))
    assert raw_stopcheck_status(server.target, [step]) == grpc.StatusCode.FAILED_PRECONDITION


def test_second_open_on_a_stream_is_failed_precondition(server, episode_id):
    open_ = pb.StopCheckRequest(open=pb.OpenSession(detector=mb.RUNMAX, episode_id=episode_id))
    assert raw_stopcheck_status(server.target, [open_, open_]) == \
        grpc.StatusCode.FAILED_PRECONDITION


@pytest.mark.parametrize("detector,episode", [("", "ep-empty-detector"), (mb.RUNMAX, "")])
def test_empty_detector_or_episode_id_is_invalid_argument(client, detector, episode):
    with pytest.raises(SessionOpenError) as raised:
        client.open_session(detector, episode)
    assert raised.value.code == grpc.StatusCode.INVALID_ARGUMENT


@pytest.mark.parametrize("episode,labels", [
    ("ep-forged\n2026-01-01T00:00:00Z  INFO fake log line", None),
    ("x" * 257, None),
    ("ep-label-newline", {"robot": "r1\rINFO forged"}),
    ("ep-too-many-labels", {f"k{i}": "v" for i in range(33)}),
])
def test_logged_client_text_is_bounded_and_printable(client, episode, labels):
    with pytest.raises(SessionOpenError) as raised:
        client.open_session(mb.RUNMAX, episode, labels=labels)
    assert raised.value.code == grpc.StatusCode.INVALID_ARGUMENT


def test_unknown_detector_is_not_found(client, episode_id):
    with pytest.raises(SessionOpenError) as raised:
        client.open_session("no-such-detector", episode_id)
    assert raised.value.code == grpc.StatusCode.NOT_FOUND


def test_uncalibrated_detector_on_stopcheck_is_failed_precondition(client, episode_id):
    with pytest.raises(SessionOpenError) as raised:
        client.open_session(mb.UNCALIBRATED, episode_id)
    assert raised.value.code == grpc.StatusCode.FAILED_PRECONDITION


def test_two_streams_claiming_one_episode_id(client, episode, episode_id):
    obs, act = episode
    with client.open_session(mb.RUNMAX, episode_id) as first:
        with pytest.raises(SessionOpenError) as raised:
            client.open_session(mb.INST, episode_id)
        assert raised.value.code == grpc.StatusCode.ALREADY_EXISTS
        # The first session is not disturbed by the refused claim.
        assert first.step(obs[0], act[0]).accepted


def open_when_a_slot_is_free(client, episode_id: str, wait_s: float = 2.0):
    """Opens a session, retrying RESOURCE_EXHAUSTED for a moment: a session closed just before
    (here or in an earlier test on the same server) may take the server a moment to drop."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return client.open_session(mb.RUNMAX, episode_id)
        except SessionOpenError as error:
            if error.code != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def test_session_table_full_is_resource_exhausted(limits_server, episode_id):
    with StopCheckClient(limits_server.target, step_deadline_s=5.0) as client:
        first = open_when_a_slot_is_free(client, episode_id + "-1")
        second = open_when_a_slot_is_free(client, episode_id + "-2")
        with pytest.raises(SessionOpenError) as raised:
            client.open_session(mb.RUNMAX, episode_id + "-3")
        assert raised.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
        first.close()
        # Closing a session frees its slot.
        open_when_a_slot_is_free(client, episode_id + "-3").close()
        second.close()


def test_idle_session_closed_with_deadline_exceeded_and_id_freed(idle_server, episode, episode_id):
    obs, act = episode
    with StopCheckClient(idle_server.target, step_deadline_s=5.0) as client:
        session = client.open_session(mb.RUNMAX, episode_id)
        assert session.idle_timeout_ms == IDLE_TIMEOUT_MS
        assert session.step(obs[0], act[0]).accepted
        deadline = time.monotonic() + IDLE_TIMEOUT_MS / 1000 + 5.0
        while not session.broken and time.monotonic() < deadline:
            time.sleep(0.02)
        assert session.broken and session.stream_status == grpc.StatusCode.DEADLINE_EXCEEDED
        decision = session.step(obs[1], act[1])
        assert decision.fail_closed and decision.stop
        assert decision.fail_closed_cause == FailClosedCause.RPC_ERROR
        assert decision.status_code == grpc.StatusCode.DEADLINE_EXCEEDED
        session.close()
        # The episode id is free again.
        with client.open_session(mb.RUNMAX, episode_id) as again:
            assert again.step(obs[0], act[0]).accepted


def test_oversized_step_ends_stream_resource_exhausted(client, episode, episode_id):
    obs, act = episode
    with client.open_session(mb.RUNMAX, episode_id) as session:
        assert session.step(obs[0], act[0]).accepted
        decision = session.step(np.zeros(OVERSIZED_FLOATS, np.float32), act[1])
        assert decision.fail_closed and decision.stop, decision
        assert decision.status_code == grpc.StatusCode.RESOURCE_EXHAUSTED, decision


def test_oversized_score_episodes_is_resource_exhausted(client, fixtures):
    obs, act = mb.normal_episode(fixtures.statistics, seed=61, length=50)
    big = np.zeros((OVERSIZED_FLOATS // obs.shape[1] + 1, obs.shape[1]), np.float32)
    with pytest.raises(PolicyStopError) as raised:
        client.score_episodes(mb.RUNMAX, [(big, np.zeros((big.shape[0], act.shape[1])))])
    assert raised.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_score_episodes_unknown_detector_is_not_found(client, fixtures):
    with pytest.raises(PolicyStopError) as raised:
        client.score_episodes("no-such-detector", [mb.normal_episode(fixtures.statistics, 1, 3)])
    assert raised.value.code == grpc.StatusCode.NOT_FOUND


def _malformed_episodes(stats):
    obs, act = mb.normal_episode(stats, seed=62, length=6)
    nan_obs = obs.copy()
    nan_obs[3, 1] = np.nan
    inf_act = act.copy()
    inf_act[0, 0] = np.inf
    too_long = mb.normal_episode(stats, seed=63, length=51)
    return {
        "empty": pb.Episode(episode_id="bad", length=0),
        "too_long": pb.Episode(episode_id="bad", length=51,
                               observations=too_long[0].ravel(), actions=too_long[1].ravel()),
        "length_mismatch": pb.Episode(episode_id="bad", length=5, observations=obs.ravel(),
                                      actions=act.ravel()),
        "obs_size": pb.Episode(episode_id="bad", length=6, observations=obs.ravel()[:-1],
                               actions=act.ravel()),
        "act_size": pb.Episode(episode_id="bad", length=6, observations=obs.ravel(),
                               actions=np.append(act.ravel(), 0.0)),
        "nan_obs": pb.Episode(episode_id="bad", length=6, observations=nan_obs.ravel(),
                              actions=act.ravel()),
        "inf_act": pb.Episode(episode_id="bad", length=6, observations=obs.ravel(),
                              actions=inf_act.ravel()),
    }


@pytest.mark.parametrize("case", list(_malformed_episodes(mb.fixture_statistics(6, 2, 7))))
def test_malformed_episode_is_invalid_argument_naming_it(server, fixtures, case):
    good_obs, good_act = mb.normal_episode(fixtures.statistics, seed=64, length=4)
    bad = _malformed_episodes(fixtures.statistics)[case]
    bad.episode_id = f"bad-{case}"
    good = pb.Episode(episode_id="good", length=4, observations=good_obs.ravel(),
                      actions=good_act.ravel())
    # Raw stub: the high-level client derives `length` from the arrays and cannot send these.
    with grpc.insecure_channel(server.target) as channel:
        with pytest.raises(grpc.RpcError) as raised:
            pb_grpc.PolicyStopStub(channel).ScoreEpisodes(
                pb.ScoreEpisodesRequest(detector=mb.RUNMAX, episodes=[good, bad]), timeout=10)
    assert raised.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert f"bad-{case}" in raised.value.details()

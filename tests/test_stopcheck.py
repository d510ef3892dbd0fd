"""StopCheck end to end: decisions, thresholds, parity with Python, stickiness, fail-closed."""

from __future__ import annotations

import signal
import socket
import threading
import time

import grpc
import numpy as np
import pytest

from tests.fixtures import make_bundles as mb
from policystop.bundle import read_manifest
from policystop.client import (READER_THREAD_PREFIX, FailClosedCause, SessionOpenError,
                               StopCheckClient, StopReason)

T = 50


def manifest_thresholds(fixtures, name: str) -> np.ndarray:
    return np.asarray(read_manifest(fixtures.bundle(name)).calibration.thresholds, np.float32)


def run_episode(session, obs, act):
    return [session.step(o, a) for o, a in zip(obs, act)]


def reader_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith(READER_THREAD_PREFIX)]


@pytest.mark.parametrize("detector", [mb.RUNMAX, mb.INST])
def test_normal_episode_never_stops_and_matches_python(client, fixtures, episode_id, detector):
    obs, act = mb.normal_episode(fixtures.statistics, seed=11, length=T)
    with client.open_session(detector, episode_id, labels={"robot": "r1"}) as session:
        assert session.max_episode_steps == T
        assert session.detector.name == detector
        decisions = run_episode(session, obs, act)

    assert [d.index for d in decisions] == list(range(T))
    for d in decisions:
        assert d.accepted and not d.stop and not d.fail_closed, d
        assert d.reason == StopReason.UNSPECIFIED and d.stop_index is None and d.detail == ""
        assert d.server_latency_us > 0
    thresholds = manifest_thresholds(fixtures, detector)
    np.testing.assert_array_equal(np.float32([d.threshold for d in decisions]), thresholds)
    expected = mb.reference_scores(fixtures.bundle(detector), obs, act)
    np.testing.assert_allclose([d.score for d in decisions], expected, rtol=1e-5, atol=1e-5)


def test_planted_anomaly_stops_and_stays_stopped_though_score_falls(client, fixtures, episode_id):
    # Instantaneous cumulative mean: a spike at step 2 crosses, then the score decays below the
    # thresholds again; the stop must stay latched regardless.
    obs, act = mb.planted_episode(fixtures.statistics, seed=3, length=T, at=2, deviation=4.0)
    expected = mb.reference_scores(fixtures.bundle(mb.INST), obs, act)
    thresholds = manifest_thresholds(fixtures, mb.INST)
    assert mb.first_crossing(expected, thresholds) == 2
    assert any(expected[t] <= thresholds[t] for t in range(3, T)), "test premise: score falls back"

    with client.open_session(mb.INST, episode_id) as session:
        decisions = run_episode(session, obs, act)
        assert session.stopped

    assert [d.stop for d in decisions[:2]] == [False, False]
    for d in decisions[2:]:
        assert d.stop and d.accepted and not d.fail_closed, d
        assert d.reason == StopReason.THRESHOLD_CROSSED and d.stop_index == 2
    np.testing.assert_allclose([d.score for d in decisions], expected, rtol=1e-5, atol=1e-5)


def test_running_max_planted_anomaly_matches_python(client, fixtures, episode_id):
    obs, act = mb.planted_episode(fixtures.statistics, seed=5, length=T, at=17)
    expected = mb.reference_scores(fixtures.bundle(mb.RUNMAX), obs, act)
    with client.open_session(mb.RUNMAX, episode_id) as session:
        decisions = run_episode(session, obs, act)
    assert [d.stop for d in decisions] == [t >= 17 for t in range(T)]
    assert {(d.reason, d.stop_index) for d in decisions[17:]} == {
        (StopReason.THRESHOLD_CROSSED, 17)}
    np.testing.assert_allclose([d.score for d in decisions], expected, rtol=1e-5, atol=1e-5)


def test_half_close_ends_session_with_ok_and_leaves_no_threads(server, fixtures, episode_id):
    before = reader_threads()
    with StopCheckClient(server.target, step_deadline_s=5.0) as client:
        session = client.open_session(mb.RUNMAX, episode_id)
        obs, act = mb.normal_episode(fixtures.statistics, seed=1, length=2)
        assert session.step(obs[0], act[0]).accepted
        assert len(reader_threads()) == len(before) + 1
        assert session.close() == grpc.StatusCode.OK
        assert not session.broken
        # The episode id is free again once the session is closed.
        with client.open_session(mb.RUNMAX, episode_id) as again:
            assert again.step(obs[0], act[0]).index == 0
    assert reader_threads() == before


def test_step_after_close_fails_closed(client, fixtures, episode_id):
    obs, act = mb.normal_episode(fixtures.statistics, seed=1, length=1)
    session = client.open_session(mb.RUNMAX, episode_id)
    session.close()
    decision = session.step(obs[0], act[0])
    assert decision.stop and decision.fail_closed
    assert decision.fail_closed_cause == FailClosedCause.SESSION_CLOSED


# ----------------------------------------------------------------------------------------------
# Fail-closed client behaviour against a misbehaving server
# ----------------------------------------------------------------------------------------------

def test_missed_deadline_fails_closed_and_late_answer_is_not_confused(disposable_server,
                                                                      fixtures, episode_id):
    obs, act = mb.normal_episode(fixtures.statistics, seed=2, length=4)
    deadline_s = 0.3
    with StopCheckClient(disposable_server.target, step_deadline_s=deadline_s) as client:
        session = client.open_session(mb.RUNMAX, episode_id)
        assert session.step(obs[0], act[0], deadline_s=5.0).accepted

        disposable_server.freeze()
        try:
            started = time.monotonic()
            late = session.step(obs[1], act[1])
            elapsed = time.monotonic() - started
        finally:
            disposable_server.thaw()
        assert late.stop and late.fail_closed and not late.accepted
        assert late.fail_closed_cause == FailClosedCause.DEADLINE_EXCEEDED
        assert late.index == 1 and late.reason == StopReason.FAIL_CLOSED and late.stop_index == 1
        assert deadline_s <= elapsed < deadline_s + 0.5

        # The server still answers step 1 (accepted) late; the client books it, so the next
        # auto-indexed step is 2 and its answer is not mistaken for step 1's.
        after = session.step(obs[2], act[2], deadline_s=5.0)
        assert after.index == 2 and after.accepted and not after.fail_closed, after
        assert after.score is not None
        # The client's stop stays latched although the server itself never stopped.
        assert after.stop and after.reason == StopReason.FAIL_CLOSED and after.stop_index == 1
        assert session.next_index == 3 and not session.broken
        session.close()


def test_server_killed_mid_episode_fails_closed_on_every_later_step(disposable_server, fixtures,
                                                                    episode_id):
    obs, act = mb.normal_episode(fixtures.statistics, seed=4, length=10)
    with StopCheckClient(disposable_server.target, step_deadline_s=5.0) as client:
        session = client.open_session(mb.RUNMAX, episode_id)
        for t in range(3):
            assert session.step(obs[t], act[t]).accepted
        disposable_server.signal(signal.SIGKILL)
        disposable_server.process.wait(10)
        waited = time.monotonic()
        while not session.broken and time.monotonic() - waited < 5.0:
            time.sleep(0.01)

        decisions = [session.step(obs[t], act[t]) for t in range(3, 10)]
        for d in decisions:
            assert d.stop and d.fail_closed and not d.accepted, d
            assert d.fail_closed_cause == FailClosedCause.UNAVAILABLE
            assert d.status_code == grpc.StatusCode.UNAVAILABLE
            assert d.reason == StopReason.FAIL_CLOSED and d.stop_index == 3
            # A broken stream is known: no step waits for its deadline.
            assert d.client_latency_s < 1.0
        assert {d.index for d in decisions} == {3}, "nothing was accepted, the index stays"
        session.close()


def test_server_shutdown_ends_open_stream_unavailable_and_exits_cleanly(disposable_server,
                                                                        fixtures, episode_id):
    obs, act = mb.normal_episode(fixtures.statistics, seed=6, length=3)
    with StopCheckClient(disposable_server.target, step_deadline_s=5.0) as client:
        session = client.open_session(mb.RUNMAX, episode_id)
        assert session.step(obs[0], act[0]).accepted
        disposable_server.signal(signal.SIGTERM)
        # docs/server.md: open streams end with UNAVAILABLE after their in-flight step.
        waited = time.monotonic()
        while not session.broken and time.monotonic() - waited < 5.0:
            time.sleep(0.01)
        decision = session.step(obs[1], act[1])
        assert decision.stop and decision.fail_closed
        assert decision.status_code == grpc.StatusCode.UNAVAILABLE, decision
        assert disposable_server.process.wait(10) == 0
        session.close()


def test_open_against_no_server_raises_unavailable():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]   # bound but not listening: connections are refused
        with StopCheckClient(f"127.0.0.1:{port}") as client:
            with pytest.raises(SessionOpenError) as raised:
                client.open_session(mb.RUNMAX, "nobody-listens")
    assert raised.value.code == grpc.StatusCode.UNAVAILABLE


class SlowHandshakeProxy:
    """A TCP proxy that holds back the server's first bytes (its HTTP/2 SETTINGS) on every new
    connection for `delay_s`, as a loaded server or host does."""

    def __init__(self, upstream: str, delay_s: float):
        host, port = upstream.rsplit(":", 1)
        self.upstream = (host, int(port))
        self.delay_s = delay_s
        self.connections = 0
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.target = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self._sockets: list[socket.socket] = [self._listener]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                downstream, _ = self._listener.accept()
            except OSError:
                return
            self.connections += 1
            upstream = socket.create_connection(self.upstream)
            self._sockets += [downstream, upstream]
            threading.Thread(target=self._pipe, args=(downstream, upstream, 0.0),
                             daemon=True).start()
            threading.Thread(target=self._pipe, args=(upstream, downstream, self.delay_s),
                             daemon=True).start()

    @staticmethod
    def _pipe(source: socket.socket, sink: socket.socket, first_delay_s: float) -> None:
        delay = first_delay_s
        try:
            while data := source.recv(65536):
                time.sleep(delay)
                delay = 0.0
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for s in (source, sink):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        for s in self._sockets:
            s.close()


def test_open_waits_out_a_slow_connection_handshake(server, fixtures, episode_id):
    # The CI failure this guards against: under load a fresh worker's first connection took
    # longer than the 100 ms gRPC then allowed for the handshake, and opening failed UNAVAILABLE.
    proxy = SlowHandshakeProxy(server.target, delay_s=0.8)
    obs, act = mb.normal_episode(fixtures.statistics, seed=5, length=3)
    try:
        with StopCheckClient(proxy.target) as client:
            with client.open_session(mb.RUNMAX, episode_id) as session:
                decisions = run_episode(session, obs, act)
    finally:
        proxy.close()
    assert [d.accepted for d in decisions] == [True] * 3
    assert proxy.connections == 1, "the first connection attempt should have been given time"

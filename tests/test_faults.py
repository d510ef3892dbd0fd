"""Faults with real processes: a server killed and restarted mid-episode (reconnect and replay), a
client that vanishes or hangs mid-stream, a detector too slow for its deadline, a full session
table, bundles that cannot be loaded. Complements test_stopcheck.py (fail-closed without
reconnect) and test_detectors_health_reflection.py (the corrupt fixture bundles)."""

from __future__ import annotations

import json
import re
import select
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest
import torch

from tests.fixtures import make_bundles as mb
from tests.servers import health_status, start_server
from policystop.bundle import read_manifest, write_bundle
from policystop.client import FailClosedCause, SessionOpenError, StopCheckClient, StopReason

T = 50
IDLE_TIMEOUT_S = 2.0
MAX_SESSIONS = 3
SERVING = 1


def metric(server, name: str) -> float:
    match = re.search(rf"^{re.escape(name)}(?:\{{[^}}]*\}})?\s+(\S+)$", server.metrics(), re.M)
    assert match, f"no sample {name}"
    return float(match.group(1))


def open_sessions(server) -> float:
    """The sessions_open gauge (absent until the first session of the process: 0)."""
    text = server.metrics()
    return metric(server, "policystop_sessions_open") if "policystop_sessions_open " in text else 0


def wait_for(predicate, timeout_s: float, what: str, interval_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def thresholds(fixtures, name: str) -> np.ndarray:
    return np.asarray(read_manifest(fixtures.bundle(name)).calibration.thresholds, np.float32)


def copy_bundles(fixtures, models_dir, *names: str):
    models_dir.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copytree(fixtures.bundle(name), models_dir / name)
    return models_dir


# ----------------------------------------------------------------------------------------------
# A server of this module's own: a slow detector, unloadable bundles, small limits
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def faults_models(fixtures, tmp_path_factory):
    models_dir = copy_bundles(fixtures, tmp_path_factory.mktemp("faults-models"), mb.RUNMAX,
                              mb.INST)
    mb.make_slow_bundle(models_dir)
    mb.make_unloadable_bundles(models_dir)
    return models_dir


@pytest.fixture(scope="module")
def faults_server(faults_models, server_logs):
    process = start_server(faults_models, server_logs, "faults",
                           "--max-sessions", str(MAX_SESSIONS),
                           "--idle-timeout-ms", str(int(IDLE_TIMEOUT_S * 1000)),
                           "--inference-workers", "2")
    yield process
    process.stop()


# ----------------------------------------------------------------------------------------------
# Server killed and restarted mid-episode: reconnect, replay, resume; the halt stays sticky
# ----------------------------------------------------------------------------------------------

class Restartable:
    """Servers on one fixed port, started, killed and started again by the test."""

    def __init__(self, models_dir, server_logs, name):
        self.models_dir, self.server_logs, self.name = models_dir, server_logs, name
        self.port = None
        self.started = []

    def start(self, models_dir=None):
        server = start_server(models_dir or self.models_dir, self.server_logs,
                              f"{self.name}-{len(self.started)}", "--shutdown-grace-ms", "2000",
                              port=self.port)
        self.port = int(server.target.rsplit(":", 1)[1])
        self.started.append(server)
        return server

    def kill(self):
        server = self.started[-1]
        server.signal(signal.SIGKILL)
        server.process.wait(10)


@pytest.fixture
def restartable(fixtures, server_logs, tmp_path, request):
    models_dir = copy_bundles(fixtures, tmp_path / "models", mb.RUNMAX)
    servers = Restartable(models_dir, server_logs, f"restart-{request.node.name}")
    yield servers
    for server in servers.started:
        server.stop()


def step_until_accepted(session, obs, act, timeout_s: float = 60.0):
    """Asks about one step again and again, as a halted controller would, until the server
    answers it; every answer before that must be a fail-closed STOP."""
    refused = []
    deadline = time.monotonic() + timeout_s
    while True:
        decision = session.step(obs, act)
        if decision.accepted:
            return decision, refused
        assert decision.stop and decision.fail_closed, decision
        refused.append(decision)
        assert time.monotonic() < deadline, f"not resumed after {timeout_s} s: {decision}"
        time.sleep(0.05)


def test_server_restart_mid_episode_reconnects_replays_and_keeps_the_halt(restartable, fixtures,
                                                                         episode_id):
    stats, kill_at, resume_at = fixtures.statistics, 20, 35
    obs_a, act_a = mb.normal_episode(stats, seed=21, length=T)
    obs_b, act_b = mb.planted_episode(stats, seed=22, length=T, at=5)
    ref_a = mb.reference_scores(fixtures.bundle(mb.RUNMAX), obs_a, act_a)
    ref_b = mb.reference_scores(fixtures.bundle(mb.RUNMAX), obs_b, act_b)
    thr = thresholds(fixtures, mb.RUNMAX)
    assert mb.first_crossing(ref_a, thr) is None and mb.first_crossing(ref_b, thr) == 5

    server = restartable.start()
    client = StopCheckClient(server.target, step_deadline_s=2.0, reconnect=True)
    a = client.open_session(mb.RUNMAX, episode_id + "-a")
    b = client.open_session(mb.RUNMAX, episode_id + "-b")
    before_a = [a.step(obs_a[t], act_a[t]) for t in range(kill_at)]
    before_b = [b.step(obs_b[t], act_b[t]) for t in range(kill_at)]
    assert all(d.accepted and not d.stop and not d.resumed for d in before_a)
    assert [d.stop for d in before_b] == [t >= 5 for t in range(kill_at)]

    restartable.kill()
    wait_for(lambda: a.broken and b.broken, 10.0, "both streams to break")
    # The outage: every step asked about is answered STOP, fail-closed, at once (never late).
    for session, obs, act in ((a, obs_a, act_a), (b, obs_b, act_b)):
        for _ in range(5):
            d = session.step(obs[kill_at], act[kill_at])
            assert d.stop and d.fail_closed and not d.accepted and d.index == kill_at, d
            assert d.fail_closed_cause == FailClosedCause.UNAVAILABLE
            assert d.client_latency_s < 2.0
        assert not session.reconnect(0.3), "nobody listens: reconnecting cannot succeed"
        assert session.reconnect_attempts >= 1
    assert a.step(obs_a[kill_at], act_a[kill_at]).reason == StopReason.FAIL_CLOSED
    assert b.step(obs_b[kill_at], act_b[kill_at]).reason == StopReason.THRESHOLD_CROSSED

    restartable.start()   # same port, fresh process: it knows nothing of either episode
    first_a, refused_a = step_until_accepted(a, obs_a[kill_at], act_a[kill_at])
    first_b, _ = step_until_accepted(b, obs_b[kill_at], act_b[kill_at])
    assert all(d.index == kill_at for d in refused_a)
    after_a = [first_a] + [a.step(obs_a[t], act_a[t]) for t in range(kill_at + 1, resume_at)]
    after_b = [first_b] + [b.step(obs_b[t], act_b[t]) for t in range(kill_at + 1, T)]
    assert a.reconnects == 1 and b.reconnects == 1 and a.resumed

    # Resumed: real server answers, scored as if nothing had happened ...
    for d in after_a + after_b:
        assert d.accepted and d.resumed and not d.fail_closed and d.score is not None, d
    assert [d.index for d in before_a + after_a] == list(range(resume_at))
    scores_a = [d.score for d in before_a + after_a]
    scores_b = [d.score for d in before_b + after_b]
    np.testing.assert_allclose(scores_a, ref_a[:resume_at], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(scores_b, ref_b, rtol=1e-5, atol=1e-5)
    # ... but the halt is sticky: a fail-closed stop stays until the caller lifts it, and the
    # server's own stop of the first stream (reproduced by the replay) stays for good.
    for d in after_a:
        assert d.stop and d.reason == StopReason.FAIL_CLOSED and d.stop_index == kill_at, d
    for d in after_b:
        assert d.stop and d.reason == StopReason.THRESHOLD_CROSSED and d.stop_index == 5, d
    assert not b.resume(), "a stop the server decided cannot be lifted"
    assert a.resume()
    lifted = [a.step(obs_a[t], act_a[t]) for t in range(resume_at, T)]
    for d in lifted:
        assert d.accepted and not d.stop and d.reason == StopReason.UNSPECIFIED, d
        assert d.stop_index is None and d.resumed
    assert b.step(obs_b[0], act_b[0]).stop, "still halted (and step 0 is out of order now)"

    # Identical to an uninterrupted run of the same episode on the restarted server.
    with client.open_session(mb.RUNMAX, episode_id + "-uninterrupted",
                             reconnect=False) as plain:
        uninterrupted = [plain.step(o, x).score for o, x in zip(obs_a, act_a)]
    np.testing.assert_allclose(scores_a + [d.score for d in lifted], uninterrupted,
                               rtol=1e-6, atol=1e-7)
    client.close()


def test_reconnect_refuses_a_server_with_another_module(restartable, fixtures, episode_id,
                                                        tmp_path):
    """The replay checks the detector: scores from another model must not continue an episode."""
    obs, act = mb.normal_episode(fixtures.statistics, seed=23, length=10)
    server = restartable.start()
    with StopCheckClient(server.target, step_deadline_s=2.0, reconnect=True) as client:
        session = client.open_session(mb.RUNMAX, episode_id)
        for t in range(5):
            assert session.step(obs[t], act[t]).accepted
        restartable.kill()
        wait_for(lambda: session.broken, 10.0, "the stream to break")

        # The same name on the restarted server, but another module (another hash).
        other = tmp_path / "other-models"
        manifest = read_manifest(fixtures.bundle(mb.RUNMAX))
        module = torch.jit.script(mb.RunMaxDetector(fixtures.statistics, seed=99).eval())
        write_bundle(other / mb.RUNMAX, module, manifest)
        restartable.start(other)

        assert not session.reconnect(30.0)
        for t in range(5, 8):
            d = session.step(obs[t], act[t])
            assert d.stop and d.fail_closed and not d.accepted, d
            assert d.fail_closed_cause == FailClosedCause.REPLAY_MISMATCH
            assert "sha256" in d.detail
        attempts = session.reconnect_attempts
        time.sleep(0.2)
        session.step(obs[5], act[5])
        assert session.reconnect_attempts == attempts, "a mismatch is final: no more attempts"


# ----------------------------------------------------------------------------------------------
# A client that vanishes or hangs mid-stream
# ----------------------------------------------------------------------------------------------

CLIENT_SCRIPT = r"""
import json, sys, time
from policystop.client import StopCheckClient
target, detector, episode_id, steps = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
client = StopCheckClient(target, step_deadline_s=30.0)
session = client.open_session(detector, episode_id)
for obs, act in steps:
    assert session.step(obs, act).accepted
print("ready", flush=True)
time.sleep(600)
"""


@pytest.fixture
def client_process(faults_server, fixtures):
    """Starts a separate client process that opens a session, steps 3 times and then idles."""
    started = []

    def start(episode_id: str) -> subprocess.Popen:
        obs, act = mb.normal_episode(fixtures.statistics, seed=24, length=3)
        steps = json.dumps([[o.tolist(), a.tolist()] for o, a in zip(obs, act)])
        proc = subprocess.Popen([sys.executable, "-c", CLIENT_SCRIPT, faults_server.target,
                                 mb.RUNMAX, episode_id, steps], stdout=subprocess.PIPE)
        started.append(proc)
        ready, _, _ = select.select([proc.stdout], [], [], 60)
        assert ready and proc.stdout.readline().strip() == b"ready", "client did not start"
        return proc

    yield start
    for proc in started:
        proc.kill()
        proc.wait(10)


def claimed(target: str, episode_id: str) -> bool:
    """Whether the server still holds the episode id (an open with it is ALREADY_EXISTS)."""
    with StopCheckClient(target, step_deadline_s=5.0) as client:
        try:
            client.open_session(mb.RUNMAX, episode_id).close()
        except SessionOpenError as error:
            if error.code == grpc.StatusCode.ALREADY_EXISTS:
                return True
            raise
    return False


def test_killed_client_session_is_reclaimed(faults_server, client_process, episode_id):
    wait_for(lambda: open_sessions(faults_server) == 0, IDLE_TIMEOUT_S + 5, "no open sessions")
    baseline = 0
    proc = client_process(episode_id)
    assert open_sessions(faults_server) == baseline + 1
    assert claimed(faults_server.target, episode_id)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    # The kernel closes the dead process's socket: the server sees the stream reset and frees
    # the session at once, well within the idle timeout.
    wait_for(lambda: open_sessions(faults_server) == baseline,
             IDLE_TIMEOUT_S + 5, "the session to be reclaimed")
    assert not claimed(faults_server.target, episode_id)


def test_hung_client_session_is_reclaimed_after_the_idle_timeout(faults_server, client_process,
                                                                  episode_id):
    wait_for(lambda: open_sessions(faults_server) == 0,
             IDLE_TIMEOUT_S + 5, "no open sessions")
    proc = client_process(episode_id)
    last_step = time.monotonic()
    # Frozen: its connection stays open, nothing more arrives on the stream.
    proc.send_signal(signal.SIGSTOP)
    assert claimed(faults_server.target, episode_id)
    assert time.monotonic() - last_step < IDLE_TIMEOUT_S - 0.5, "test premise: checked in time"
    assert open_sessions(faults_server) == 1
    wait_for(lambda: open_sessions(faults_server) == 0,
             IDLE_TIMEOUT_S + 5, "the idle session to be reclaimed")
    reclaimed_after = time.monotonic() - last_step
    # Not before the idle timeout (the slack covers the client's "ready" reaching the test).
    assert reclaimed_after >= IDLE_TIMEOUT_S - 0.5, f"reclaimed after {reclaimed_after:.2f} s"
    assert not claimed(faults_server.target, episode_id)
    assert "session idle for more than" in faults_server.log()


# ----------------------------------------------------------------------------------------------
# A detector too slow for the deadline; other sessions unaffected
# ----------------------------------------------------------------------------------------------

def test_slow_detector_fails_closed_and_fast_sessions_keep_their_latency(faults_server, fixtures,
                                                                        episode_id):
    obs, act = mb.normal_episode(fixtures.statistics, seed=25, length=T)
    deadline_s = 0.05   # fast steps take a few ms; a slow call hundreds
    with StopCheckClient(faults_server.target, step_deadline_s=5.0) as client:
        slow = client.open_session(mb.SLOW, episode_id + "-slow", step_deadline_s=deadline_s)
        fast = [client.open_session(mb.RUNMAX, f"{episode_id}-fast{i}") for i in range(2)]
        for session in fast:
            assert session.step(obs[0], act[0]).accepted

        started = time.monotonic()
        late = slow.step(obs[0], act[0])
        elapsed = time.monotonic() - started
        assert late.stop and late.fail_closed and not late.accepted, late
        assert late.fail_closed_cause == FailClosedCause.DEADLINE_EXCEEDED
        assert late.reason == StopReason.FAIL_CLOSED and late.stop_index == 0
        assert deadline_s <= elapsed < deadline_s + 0.5

        # Keep the slow detector busy on one of the two inference workers throughout.
        done, slow_answers = threading.Event(), []

        def keep_slow_busy():
            while not done.is_set() and len(slow_answers) < T - 1:
                slow_answers.append(slow.step(obs[len(slow_answers) + 1],
                                              act[len(slow_answers) + 1], deadline_s=30.0))

        keeper = threading.Thread(target=keep_slow_busy)
        keeper.start()
        latencies = []
        try:
            # Paced, so that the fast steps arrive throughout several slow calls: behind a busy
            # single worker most of them would wait for a slow call to finish.
            for t in range(1, T):
                round_started = time.monotonic()
                for session in fast:
                    d = session.step(obs[t], act[t])
                    assert d.accepted and not d.stop and not d.fail_closed, d
                    latencies.append(d.client_latency_s)
                time.sleep(max(0.0, round_started + 0.02 - time.monotonic()))
        finally:
            done.set()
            keeper.join(60)
        assert slow_answers, "the slow detector answered nothing"
        slow_times = [d.client_latency_s for d in slow_answers]
        for d in slow_answers:
            # Answered in the end, scored, but the session stays halted (sticky fail-closed).
            assert d.accepted and d.stop and d.reason == StopReason.FAIL_CLOSED, d
        assert min(slow_times) > deadline_s
        p50, p90 = np.percentile(latencies, [50, 90])
        print(f"slow calls {len(slow_times)}, {min(slow_times):.3f}-{max(slow_times):.3f} s; fast "
              f"steps n={len(latencies)} p50 {p50 * 1e3:.1f} ms p90 {p90 * 1e3:.1f} ms max "
              f"{max(latencies) * 1e3:.1f} ms")
        assert p50 < 0.05 and p90 < min(0.25, statistics.median(slow_times) / 2), \
            (p50, p90, slow_times)


# ----------------------------------------------------------------------------------------------
# The session table is full: the newcomer is refused, live sessions go on undisturbed
# ----------------------------------------------------------------------------------------------

def open_retrying(client, detector: str, episode_id: str, wait_s: float = IDLE_TIMEOUT_S + 5):
    """Opens, retrying RESOURCE_EXHAUSTED while sessions of earlier tests are being reclaimed."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return client.open_session(detector, episode_id)
        except SessionOpenError as error:
            if error.code != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def test_full_table_refuses_newcomers_and_live_sessions_keep_stepping(faults_server, fixtures,
                                                                      episode_id):
    episodes = [mb.normal_episode(fixtures.statistics, seed=40 + i, length=T)
                for i in range(MAX_SESSIONS)]
    refs = [mb.reference_scores(fixtures.bundle(mb.RUNMAX), o, a) for o, a in episodes]
    with StopCheckClient(faults_server.target, step_deadline_s=5.0) as client, \
            StopCheckClient(faults_server.target, step_deadline_s=5.0) as newcomer:
        live = [open_retrying(client, mb.RUNMAX, f"{episode_id}-{i}") for i in range(MAX_SESSIONS)]
        decisions = [[] for _ in live]
        refused = 0
        for t in range(T):
            for i, session in enumerate(live):
                obs, act = episodes[i]
                decisions[i].append(session.step(obs[t], act[t]))
            if t % 5 == 0:
                with pytest.raises(SessionOpenError) as raised:
                    newcomer.open_session(mb.INST, f"{episode_id}-newcomer-{t}")
                assert raised.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
                assert "session table full" in raised.value.details
                refused += 1
        assert refused == T // 5
        assert open_sessions(faults_server) == MAX_SESSIONS
        for ds, ref in zip(decisions, refs):
            assert all(d.accepted and not d.stop and not d.fail_closed for d in ds)
            np.testing.assert_allclose([d.score for d in ds], ref, rtol=1e-5, atol=1e-5)
        live[0].close()
        open_retrying(newcomer, mb.INST, f"{episode_id}-newcomer-last", wait_s=5).close()
        for session in live[1:]:
            assert session.close() == grpc.StatusCode.OK


# ----------------------------------------------------------------------------------------------
# Bundles whose module cannot be loaded: refused by name, the others serve
# ----------------------------------------------------------------------------------------------

UNLOADABLE_REASON = {"broken-module": "TorchScript load failed", "missing-module": "cannot read"}


def test_unloadable_bundles_are_refused_by_name_and_the_others_serve(faults_server, fixtures,
                                                                     episode_id):
    assert health_status(faults_server.target, "") == SERVING
    for name in (mb.RUNMAX, mb.INST, mb.SLOW):
        assert health_status(faults_server.target, f"policystop.detector.{name}") == SERVING
    log = re.sub(r"\x1b\[[0-9;]*m", "", faults_server.log())
    for name, reason in UNLOADABLE_REASON.items():
        with pytest.raises(grpc.RpcError) as raised:
            health_status(faults_server.target, f"policystop.detector.{name}")
        assert raised.value.code() == grpc.StatusCode.NOT_FOUND
        lines = [line for line in log.splitlines() if name in line and "refused" in line]
        assert lines and reason in lines[0], lines
    assert metric(faults_server, "policystop_bundles_refused") == len(mb.UNLOADABLE_BUNDLES)
    assert metric(faults_server, "policystop_bundles_loaded") == 3
    with StopCheckClient(faults_server.target, step_deadline_s=5.0) as client:
        assert sorted(d.name for d in client.list_detectors()) == sorted(
            [mb.RUNMAX, mb.INST, mb.SLOW])
        obs, act = mb.normal_episode(fixtures.statistics, seed=26, length=3)
        with open_retrying(client, mb.INST, episode_id) as session:
            assert all(session.step(o, a).accepted for o, a in zip(obs, act))

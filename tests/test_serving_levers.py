"""The serving levers (BENCHMARKS.md), end to end: cross-session batching, the `receptive_field()`
window, the `score_step` streams of the real sub-trajectory CNN, of the two time-indexed kinds
(the envelope and phase-conditioned novelty) and of the progress lag (scored as the lag and as
the rate, whose state holds two floats), and `--score-every`. Each must
leave every served score equal to the full-prefix score of the same module computed in Python (to
1e-5), except where --score-every repeats a score by design.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tests.fixtures import make_bundles as mb
from tests.servers import start_server
from policystop.bundle import Manifest, write_bundle
from policystop.calibrate import calibrate_bundle
from policystop.client import StopCheckClient, StopReason
from policystop.detectors import make_detector
from policystop.detectors.combination import combine_bundles
from policystop.detectors.common import Trajectory

T = 50
WINDOWED = "lever-windowed"
LYING = "lever-lying-window"
STREAMED = "lever-cnn-stream"
ENVELOPE = "lever-envelope"
NOVELTY = "lever-phase-novelty"
EITHER = "lever-novelty-or-envelope"
LYING_STREAM = "lever-lying-stream"
FRAGILE_STREAM = "lever-fragile-stream"
HUGE_STREAM = "lever-huge-stream"
PROGRESS_LAG = "lever-progress-lag"
PROGRESS_RATE = "lever-progress-rate"


class WindowedDetector(torch.nn.Module):
    """Per-step score from a causal conv over the last `kernel` steps: receptive field = kernel."""

    def __init__(self, stats: mb.Statistics, kernel: int = 4):
        super().__init__()
        self.register_buffer("obs_mean", torch.tensor(stats.obs_mean))
        self.register_buffer("obs_std", torch.tensor(stats.obs_std))
        generator = torch.Generator().manual_seed(5)
        self.conv = torch.nn.Conv1d(stats.obs_dim + stats.act_dim, 3, kernel)
        with torch.no_grad():
            self.conv.weight.copy_(torch.randn(self.conv.weight.shape, generator=generator) * 0.3)
        self.kernel = kernel

    def forward(self, obs, act, lengths):
        z = (obs - self.obs_mean) / self.obs_std
        x = torch.cat([z, act], dim=-1).transpose(1, 2)
        h = self.conv(F.pad(x, (self.kernel - 1, 0)))
        return (z * z).mean(dim=-1) + torch.tanh(h).pow(2).mean(dim=1)

    @torch.jit.export
    def score_last(self, obs, act, lengths):
        last = (lengths - 1).unsqueeze(1)
        return self.forward(obs, act, lengths).gather(1, last).squeeze(1)

    @torch.jit.export
    def receptive_field(self) -> int:
        return self.kernel


class LyingWindow(mb.CumulativeMeanDetector):
    """Claims a receptive field of 1 but scores the whole prefix: the server must refuse it."""

    @torch.jit.export
    def receptive_field(self) -> int:
        return 1


class LyingStream(mb.CumulativeMeanDetector):
    """Declares a stream whose `score_step` does not give the prefix scores: must be refused."""

    @torch.jit.export
    def stream_spec(self) -> tuple[int, int]:
        return 2, 1

    @torch.jit.export
    def score_step(self, state: torch.Tensor, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.score_last(obs, act, torch.full_like(lengths, obs.shape[1])), state


class HugeStream(LyingStream):
    """Declares a state of 2^30 floats per session (4 GiB): refused before any is allocated."""

    @torch.jit.export
    def stream_spec(self) -> tuple[int, int]:
        return 1, 1 << 30


class FragileStream(mb.CumulativeMeanDetector):
    """Streams its cumulative mean with the running sum as state. An observation near 1000 adds
    exp(obs - 900) (zero in float32 for any ordinary input), which overflows the sum to inf:
    finite input, lost state."""

    @torch.jit.export
    def stream_spec(self) -> tuple[int, int]:
        return 1, 1

    @torch.jit.export
    def score_step(self, state: torch.Tensor, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        step = self.forward(obs, act, lengths)[:, 0]  # the mean of one step: its feature
        total = state[:, 0] + step + torch.exp(obs[:, 0, 0] - 900.0)
        return total / lengths, total[:, None]


def trained_streaming(kind: str, stats: mb.Statistics, **config) -> torch.jit.ScriptModule:
    """A real detector of `kind` that streams through `score_step`, briefly trained on fixture
    episodes (and, for a kind that learns from rollouts, on fixture rollouts whose progress rises
    at rates of their own)."""
    episodes = [Trajectory(*mb.normal_episode(stats, seed=300 + i, length=T)) for i in range(16)]
    detector = make_detector(kind, horizon=T, **config)
    rollouts = [Trajectory(*mb.normal_episode(stats, seed=320 + i, length=T),
                           signals={"progress": np.minimum(np.arange(1, T + 1) * (i + 1) / (4 * T),
                                                           1.0)})
                for i in range(8)] if detector.requires_dynamics else ()
    detector.fit(episodes[:12], episodes[12:], seed=0, dynamics=rollouts)
    return torch.jit.script(detector.module)


@pytest.fixture(scope="module")
def lever_models(tmp_path_factory):
    models = tmp_path_factory.mktemp("lever-models")
    fixtures = mb.make_fixture_bundles(models)
    stats = fixtures.statistics

    def calibrated(name: str, kind: str, module: torch.jit.ScriptModule, seed: int,
                   aggregation: str = "running_max") -> None:
        write_bundle(models / name, module, mb._manifest(
            kind, stats, T, aggregation, seed, mb._calibrate(module, aggregation, stats, T,
                                                             400 + seed)))

    def refused(name: str, kind: str, module: torch.jit.ScriptModule) -> None:
        write_bundle(models / name, module, Manifest(
            kind=kind, obs_dim=stats.obs_dim, act_dim=stats.act_dim, max_horizon=T,
            aggregation="instantaneous", calibration=None))

    calibrated(WINDOWED, "fixture_windowed", torch.jit.script(WindowedDetector(stats).eval()), 0)
    calibrated(STREAMED, "cnn_ensemble", trained_streaming("cnn_ensemble", stats, epochs=1), 1)
    calibrated(ENVELOPE, "envelope", trained_streaming("envelope", stats), 7)
    calibrated(NOVELTY, "phase_novelty", trained_streaming("phase_novelty", stats), 8)
    for name, score in ((PROGRESS_LAG, "lag"), (PROGRESS_RATE, "rate")):
        calibrated(name, "progress_lag", trained_streaming(
            "progress_lag", stats, epochs=3, hidden=16, members=2, score=score, start_at=0.05),
                   10, aggregation="instantaneous")
    # novelty OR envelope, alpha split between them (the combination streams both states)
    combine_bundles(models / NOVELTY, models / ENVELOPE, models / EITHER)
    rng = np.random.default_rng(409)
    calibrate_bundle(models / EITHER, [Trajectory(*mb.draw_episode(stats, rng, T, scale=1.0))
                                       for _ in range(40)], 0.2, "demonstrations")
    calibrated(FRAGILE_STREAM, "fixture_fragile_stream",
               torch.jit.script(FragileStream(stats, seed=5).eval()), 2)
    refused(LYING, "fixture_lying", torch.jit.script(LyingWindow(stats, seed=3).eval()))
    refused(LYING_STREAM, "fixture_lying_stream", torch.jit.script(LyingStream(stats, seed=4).eval()))
    refused(HUGE_STREAM, "fixture_huge_stream", torch.jit.script(HugeStream(stats, seed=6).eval()))
    return fixtures


@pytest.fixture(scope="module")
def batching_server(lever_models, server_logs):
    # a long batch wait makes concurrent sessions' steps share module calls
    process = start_server(lever_models.models_dir, server_logs, "levers-batching",
                           "--max-batch", "16", "--batch-wait-us", "3000")
    yield process
    process.stop()


def run_sessions(target: str, detector: str, episodes: list, prefix: str) -> list[list[float]]:
    scores: list[list[float] | None] = [None] * len(episodes)
    errors: list[BaseException] = []

    def one(i: int) -> None:
        try:
            with StopCheckClient(target, step_deadline_s=10.0) as client, \
                    client.open_session(detector, f"{prefix}-{i}") as session:
                obs, act = episodes[i]
                decisions = [session.step(o, a) for o, a in zip(obs, act)]
                assert all(d.accepted and not d.fail_closed for d in decisions), decisions
                scores[i] = [d.score for d in decisions]
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(episodes))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    return scores


@pytest.mark.parametrize("detector", [mb.RUNMAX, mb.INST, WINDOWED, STREAMED, ENVELOPE, NOVELTY,
                                      EITHER, PROGRESS_LAG, PROGRESS_RATE])
def test_batched_concurrent_sessions_match_python(batching_server, lever_models, detector):
    episodes = [mb.normal_episode(lever_models.statistics, seed=100 + i, length=T)
                for i in range(8)]
    served = run_sessions(batching_server.target, detector, episodes, f"batch-{detector}")
    for (obs, act), scores in zip(episodes, served):
        expected = mb.reference_scores(lever_models.bundle(detector), obs, act)
        np.testing.assert_allclose(scores, expected, rtol=1e-5, atol=1e-5)
        if detector == PROGRESS_RATE:
            # the rate's second float of state is exercised: 0 before the start, a rate after
            assert expected[0] == 0.0 and (expected != 0.0).any()


def test_a_streaming_claim_that_changes_scores_is_refused(batching_server):
    log = batching_server.log()
    assert LYING in log and "receptive_field" in log, log[-3000:]
    assert LYING_STREAM in log and "streaming a whole episode gave" in log, log[-3000:]
    assert HUGE_STREAM in log and "1 <= state size <= 16384" in log, log[-3000:]
    with StopCheckClient(batching_server.target) as client:
        names = {d.name for d in client.list_detectors()}
    assert {WINDOWED, STREAMED, ENVELOPE, NOVELTY} <= names and not {LYING, LYING_STREAM, HUGE_STREAM} & names


def test_a_lost_stream_state_stops_the_episode_and_scores_nothing_after(batching_server,
                                                                      lever_models):
    obs, act = mb.normal_episode(lever_models.statistics, seed=9, length=T)
    expected = mb.reference_scores(lever_models.bundle(FRAGILE_STREAM), obs, act)
    blown = obs[3].copy()
    blown[0] = 1000.0
    with StopCheckClient(batching_server.target) as client, \
            client.open_session(FRAGILE_STREAM, "fragile-stream") as session:
        scores = [session.step(obs[t], act[t]).score for t in range(3)]
        np.testing.assert_allclose(scores, expected[:3], rtol=1e-5, atol=1e-5)
        failed = session.step(blown, act[3])
        assert failed.accepted and failed.stop and failed.stop_index == 3, failed
        assert failed.reason == StopReason.DETECTOR_FAILURE
        for t in (4, 5):
            later = session.step(obs[t], act[t])
            assert later.accepted and later.stop and later.score is None, later
            assert later.reason == StopReason.DETECTOR_FAILURE and later.stop_index == 3
            assert "lost at step 3" in later.detail, later


def test_score_every_k_repeats_scores_between_scored_steps(lever_models, server_logs):
    k = 3
    server = start_server(lever_models.models_dir, server_logs, "levers-score-every",
                          "--score-every", str(k))
    try:
        obs, act = mb.normal_episode(lever_models.statistics, seed=7, length=T)
        # one after the other, so the sessions open in this order: phases 0, 1, 2 (mod k)
        (inst,) = run_sessions(server.target, mb.INST, [(obs, act)], "every-inst")
        (windowed,) = run_sessions(server.target, WINDOWED, [(obs, act)], "every-win")
        (inst_phase2,) = run_sessions(server.target, mb.INST, [(obs, act)], "every-inst-2")
        (streamed,) = run_sessions(server.target, STREAMED, [(obs, act)], "every-stream")
    finally:
        server.stop()
    expected = mb.reference_scores(lever_models.bundle(mb.INST), obs, act)
    for t in range(T):
        scored = t - t % k
        assert inst[t] == pytest.approx(expected[scored], rel=1e-5, abs=1e-5), t
    # the third session's phase 2 scores steps 0, 1, 4, 7, ...: (t + 2) % k == 0
    for t in range(T):
        scored = 0 if t == 0 else t - (t + 2) % k
        assert inst_phase2[t] == pytest.approx(expected[scored], rel=1e-5, abs=1e-5), t
    # detectors with a receptive field or a stream are cheap per step: always scored
    np.testing.assert_allclose(windowed, mb.reference_scores(lever_models.bundle(WINDOWED), obs, act),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(streamed, mb.reference_scores(lever_models.bundle(STREAMED), obs, act),
                               rtol=1e-5, atol=1e-5)

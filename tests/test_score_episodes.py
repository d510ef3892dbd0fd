"""ScoreEpisodes end to end: prefix scores equal Python's, stop_index is the first crossing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.fixtures import make_bundles as mb
from policystop.bundle import read_manifest


@dataclasses.dataclass
class RecordedEpisode:
    """The shape a recorded data set yields: .state/.action, and an id."""

    episode_id: str
    state: np.ndarray
    action: np.ndarray


def mixed_episodes(stats):
    """Normal and planted episodes of several lengths, 1 and max_horizon included."""
    return [
        mb.normal_episode(stats, seed=21, length=50),
        mb.normal_episode(stats, seed=22, length=1),
        mb.planted_episode(stats, seed=23, length=30, at=12),
        mb.planted_episode(stats, seed=24, length=50, at=0),
        mb.normal_episode(stats, seed=25, length=17),
    ]


@pytest.mark.parametrize("detector", [mb.RUNMAX, mb.INST, mb.FRAGILE])
def test_scores_and_stop_index_match_python(client, fixtures, detector):
    episodes = mixed_episodes(fixtures.statistics)
    thresholds = np.asarray(read_manifest(fixtures.bundle(detector)).calibration.thresholds,
                            np.float32)
    results = client.score_episodes(detector, episodes)

    assert [r.episode_id for r in results] == [str(i) for i in range(len(episodes))]
    expected_stops = []
    for (obs, act), result in zip(episodes, results):
        expected = mb.reference_scores(fixtures.bundle(detector), obs, act)
        assert result.scores.shape == (obs.shape[0],)
        np.testing.assert_allclose(result.scores, expected, rtol=1e-5, atol=1e-5)
        assert result.stop_index == mb.first_crossing(expected, thresholds)
        expected_stops.append(result.stop_index)
    # The premise that makes the comparison meaningful: normal ones pass, planted ones stop.
    assert expected_stops == [None, None, 12, 0, None]


def test_uncalibrated_detector_scores_without_stop_index(client, fixtures):
    episodes = mixed_episodes(fixtures.statistics)
    results = client.score_episodes(mb.UNCALIBRATED, episodes)
    for (obs, act), result in zip(episodes, results):
        expected = mb.reference_scores(fixtures.bundle(mb.UNCALIBRATED), obs, act)
        np.testing.assert_allclose(result.scores, expected, rtol=1e-5, atol=1e-5)
        assert result.stop_index is None


def test_objects_with_state_and_action_and_their_ids(client, fixtures):
    stats = fixtures.statistics
    recorded = [RecordedEpisode(f"demo-{i}", *mb.normal_episode(stats, seed=30 + i, length=8 + i))
                for i in range(3)]
    results = client.score_episodes(mb.RUNMAX, recorded)
    assert [r.episode_id for r in results] == ["demo-0", "demo-1", "demo-2"]
    for episode, result in zip(recorded, results):
        np.testing.assert_allclose(
            result.scores, mb.reference_scores(fixtures.bundle(mb.RUNMAX), episode.state,
                                               episode.action), rtol=1e-5, atol=1e-5)


def test_stopcheck_and_score_episodes_agree(client, fixtures, episode_id):
    obs, act = mb.planted_episode(fixtures.statistics, seed=40, length=25, at=9)
    [batch] = client.score_episodes(mb.RUNMAX, [(obs, act)])
    with client.open_session(mb.RUNMAX, episode_id) as session:
        streamed = [session.step(o, a) for o, a in zip(obs, act)]
    np.testing.assert_allclose([d.score for d in streamed], batch.scores, rtol=1e-5, atol=1e-5)
    assert batch.stop_index == 9
    assert min(d.index for d in streamed if d.stop) == batch.stop_index

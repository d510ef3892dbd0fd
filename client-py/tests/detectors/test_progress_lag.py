"""The progress lag learns, from unlabelled rollouts' progress signal, how much each step moves the
task on, and scores a rollout by the share of the task it still has to do."""

import numpy as np
import pytest
import torch
from synthetic_episodes import episodes, progress_rollouts, with_progress

from policystop.detectors import Trajectory, make_detector
from policystop.detectors.common import pad_episodes
from policystop.detectors.progress_lag import ProgressLagScorer, progress_samples


def test_each_change_is_paired_with_the_progress_visible_after_it():
    obs = np.arange(12, dtype=np.float32).reshape(4, 3)
    act = np.arange(8, dtype=np.float32).reshape(4, 2)
    progress = np.array([0.0, 0.25, 0.5, 1.0])  # after each action
    (before, after, action, visible), = progress_samples(
        [Trajectory(obs, act, signals={"progress": progress})])
    # obs[t + 1] is what act[t] led to, and progress[t] is the task after act[t]
    np.testing.assert_array_equal(before, obs[:3])
    np.testing.assert_array_equal(after, obs[1:])
    np.testing.assert_array_equal(action, act[:3])
    np.testing.assert_array_equal(visible, progress[:3])
    # an episode without the signal (a demonstration) teaches nothing
    assert progress_samples([Trajectory(obs, act)]) == []


def test_a_slower_rollout_has_more_left_to_do_at_the_same_step(trained):
    detector = trained["progress_lag"]
    base = episodes(seed=40, n=8, lengths=(85, 90))  # as long as the rollouts it learnt from
    brisk = [with_progress(e, 1.0) for e in base]
    slow = [with_progress(e, 0.4) for e in base]  # the same states, a third of the task done
    for step in (20, 50, 80):
        left_brisk = np.array([detector.score_prefixes(e)[step] for e in brisk])
        left_slow = np.array([detector.score_prefixes(e)[step] for e in slow])
        assert (left_slow > left_brisk).all(), step
        # the score is the estimated share still to do: close to the true one
        true_brisk = 1.0 - np.array([e.signals["progress"][step - 1] for e in brisk])
        assert np.abs(left_brisk - true_brisk).mean() < 0.1, step
    # nothing is done before the first action
    assert detector.score_prefixes(brisk[0])[0] == 1.0


def test_it_is_refused_without_rollouts_that_recorded_progress(demos):
    train, val = demos
    with pytest.raises(ValueError, match="learns from unlabelled policy rollouts"):
        make_detector("progress_lag", epochs=1).fit(train, val, seed=0)
    with pytest.raises(ValueError, match="0 of 3 recorded it"):
        make_detector("progress_lag", epochs=1).fit(train, val, seed=0,
                                                    dynamics=episodes(seed=5, n=3))


def test_the_same_seed_fits_the_same_increments(demos):
    train, val = demos
    rollouts = progress_rollouts(seed=6, n=10)
    a, b = (make_detector("progress_lag", epochs=3, hidden=16, members=2) for _ in range(2))
    a.fit(train, val, seed=1, dynamics=rollouts)
    b.fit(train, val, seed=1, dynamics=rollouts)
    episode = rollouts[0]
    np.testing.assert_array_equal(a.score_prefixes(episode), b.score_prefixes(episode))
    with torch.no_grad():
        for pa, pb in zip(a.module.parameters(), b.module.parameters()):
            torch.testing.assert_close(pa, pb, rtol=0, atol=0)


def test_the_rate_counts_the_progress_per_step_from_the_step_the_sum_passed_the_start(trained):
    lag = trained["progress_lag"].module
    rollouts = progress_rollouts(seed=41, n=4)
    obs, act, lengths = pad_episodes(rollouts)
    with torch.no_grad():
        total = (1.0 - lag(obs, act, lengths)).double().numpy()
        start_at = float(np.median(total[:, 30]))
        rate = ProgressLagScorer(lag.scaler, lag.model, lag.delta_scale, lag.horizon, "rate",
                                 start_at, 10.0).eval()
        scores = rate(obs, act, lengths).double().numpy()
    started_by_30 = 0
    for row, length in zip(range(len(rollouts)), lengths.tolist()):
        passed = np.flatnonzero(total[row, :length] > start_at)
        assert len(passed), "every rollout makes progress"
        start = passed[0]
        started_by_30 += start <= 30
        steps = np.arange(length)
        # by hand: nothing before the start, then the sum over the steps since it (smoothed)
        since = np.maximum(steps - start, 0) + 10.0
        expected = np.where(steps >= start, -total[row, :length] / since, 0.0)
        np.testing.assert_allclose(scores[row, :length], expected, rtol=1e-5, atol=1e-7)
    assert 0 < started_by_30 < len(rollouts)  # the start differs between rollouts
    with pytest.raises(ValueError, match="neither 'lag' nor 'rate'"):
        ProgressLagScorer(lag.scaler, lag.model, lag.delta_scale, lag.horizon, "share")

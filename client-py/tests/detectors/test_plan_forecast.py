"""The plan forecast reads the policy's planned chunk: a demonstration's plan is what it did next,
a recorded plan is used as recorded, and a plan that leads away from the demonstrations raises the
score at the step the plan is made, before any of it is executed."""

import numpy as np
import pytest
import torch
from synthetic_episodes import episodes

from policystop.detectors import Trajectory
from policystop.detectors.common import module_actions, pad_episodes, planned_chunks


def test_a_demonstration_planned_its_next_actions_and_holds_its_last():
    act = np.arange(10, dtype=np.float32).reshape(5, 2)
    demo = Trajectory(np.zeros((5, 3), np.float32), act)
    plan = planned_chunks(demo, 3)
    assert plan.shape == (5, 3, 2)
    np.testing.assert_array_equal(plan[0], act[0:3])
    np.testing.assert_array_equal(plan[3], act[[3, 4, 4]])
    np.testing.assert_array_equal(plan[4], act[[4, 4, 4]])
    rows = module_actions(demo, 3)
    assert rows.shape == (5, 2 * 4)
    np.testing.assert_array_equal(rows[:, :2], act)
    np.testing.assert_array_equal(rows[1, 2:], act[1:4].reshape(-1))
    np.testing.assert_array_equal(module_actions(demo, 0), act)


def test_a_recorded_plan_is_used_and_must_cover_the_steps():
    act = np.ones((4, 2), np.float32)
    recorded = np.random.default_rng(0).standard_normal((4, 5, 2)).astype(np.float32)
    rollout = Trajectory(np.zeros((4, 3), np.float32), act, recorded)
    np.testing.assert_array_equal(planned_chunks(rollout, 3), recorded[:, :3])
    with pytest.raises(ValueError, match="does not hold 6 planned actions"):
        planned_chunks(rollout, 6)
    with pytest.raises(ValueError, match="for each of 4 steps"):
        planned_chunks(Trajectory(rollout.obs, act, recorded[:3]), 3)
    obs, wide, lengths = pad_episodes([rollout], horizon=6, plan_steps=3)
    assert wide.shape == (1, 6, 2 * 4) and lengths.tolist() == [4]
    np.testing.assert_array_equal(wide[0, :4, 2:].numpy(), recorded[:, :3].reshape(4, -1))


def test_a_plan_leading_away_raises_the_score_before_it_is_executed(trained):
    detector = trained["plan_forecast"]
    episode = episodes(seed=8, n=1)[0]
    steps = detector.plan_steps
    honest = planned_chunks(episode, steps)
    # the same executed steps, but from step 30 on the policy plans to push its actions far out
    deviant = honest.copy()
    deviant[30:, 1:] += 4.0
    scores_honest = detector.score_prefixes(Trajectory(episode.obs, episode.act, honest))
    scores_deviant = detector.score_prefixes(Trajectory(episode.obs, episode.act, deviant))
    np.testing.assert_allclose(scores_deviant[:30], scores_honest[:30], rtol=1e-6)
    assert scores_deviant[30] > 2 * scores_honest[30]
    # a demonstration's own plan is what it did next: the same scores as no plan at all
    np.testing.assert_allclose(detector.score_prefixes(episode), scores_honest, rtol=1e-6)


def test_the_imagined_band_is_wider_where_the_forecast_errs(trained):
    scorer = trained["plan_forecast"].module
    inv_sigma = scorer.inv_sigma  # [horizon, H + 1, Do]
    assert inv_sigma.shape[1] == trained["plan_forecast"].plan_steps + 1
    # h = 0 is the observation itself (the envelope's band); every lookahead is at most as tight
    assert torch.all(inv_sigma[:, 1:] <= inv_sigma[:, :1] + 1e-6)
    assert torch.any(inv_sigma[:, -1] < inv_sigma[:, 0])

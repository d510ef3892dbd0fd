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


def test_the_imagined_band_is_wider_where_the_forecast_errs(demos):
    from policystop.detectors import make_detector

    train, val = demos
    inflated = make_detector("plan_forecast", error_inflation=True, epochs=5, hidden=32, layers=2)
    inflated.fit(train, val, seed=0)
    inv_sigma = inflated.module.inv_sigma  # [horizon, H + 1, Do]
    assert inv_sigma.shape[1] == inflated.plan_steps + 1
    # h = 0 is the observation itself (the envelope's band); every lookahead is at most as tight
    assert torch.all(inv_sigma[:, 1:] <= inv_sigma[:, :1] + 1e-6)
    assert torch.any(inv_sigma[:, -1] < inv_sigma[:, 0])
    plain = make_detector("plan_forecast", error_inflation=False, epochs=5, hidden=32, layers=2)
    plain.fit(train, val, seed=0)
    torch.testing.assert_close(plain.module.inv_sigma[:, 1:],
                               plain.module.inv_sigma[:, :1].expand_as(plain.module.inv_sigma[:, 1:]))


def test_the_nearest_judge_streams_like_its_full_prefix_and_sees_the_plan(demos, tmp_path):
    from policystop.bundle import load_bundle
    from policystop.detectors import make_detector

    train, val = demos
    detector = make_detector("plan_forecast", judge="nearest", epochs=5, hidden=32, layers=2,
                             bank_size=32)
    detector.fit(train, val, seed=0)
    module, manifest = load_bundle(detector.export(tmp_path / "nearest"))
    assert manifest.plan_steps == detector.plan_steps
    episode = episodes(seed=9, n=1)[0]
    obs, act, lengths = pad_episodes([episode], plan_steps=detector.plan_steps)
    steps = int(lengths[0])
    with torch.no_grad():
        full = module(obs[:, :steps], act[:, :steps], lengths)
        streamed = torch.stack([module.score_step(torch.zeros(1, 1), obs[:, k - 1:k],
                                                  act[:, k - 1:k], torch.tensor([k]))[0]
                                for k in range(1, steps + 1)], dim=1)
        eager = detector.module(obs[:, :steps], act[:, :steps], lengths)
    torch.testing.assert_close(streamed, full, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(eager, full, rtol=1e-5, atol=1e-5)
    deviant = planned_chunks(episode, detector.plan_steps).copy()
    deviant[20:, 1:] += 4.0
    pushed = detector.score_prefixes(Trajectory(episode.obs, episode.act, deviant))
    assert pushed[20] > detector.score_prefixes(episode)[20]


def test_rollouts_teach_only_a_kind_that_learns_dynamics(demos):
    from policystop.detectors import make_detector

    train, val = demos
    with pytest.raises(ValueError, match="takes no rollouts"):
        make_detector("envelope").fit(train, val, seed=0, dynamics=train[:2])
    detector = make_detector("plan_forecast", epochs=2, hidden=16, layers=1)
    info = detector.fit(train, val, seed=0, dynamics=episodes(seed=12, n=6, anomalous=True))
    assert info["n_dynamics_rollouts"] == 6

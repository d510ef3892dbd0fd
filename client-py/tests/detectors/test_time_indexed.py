"""The two time-indexed kinds beyond the paper: the physical envelope and phase-conditioned
novelty. Their scores follow their definitions, depend on the step, stream through `score_step`
exactly, and the envelope's calibrated false-stop rate holds on exchangeable episodes."""

import math

import numpy as np
import pytest
import torch
from synthetic_episodes import episodes

from policystop.calibrate import functional_conformal
from policystop.detectors import make_detector, score_episodes
from policystop.detectors.envelope import held_observations, pooled_statistics
from policystop.metrics import stop_steps


def test_envelope_score_is_the_largest_standardised_deviation(demos):
    train, _ = demos
    detector = make_detector("envelope", pool=3)
    detector.fit(train, train[:4], seed=0)
    mean, std = pooled_statistics(held_observations(train, 200), 3)
    floor = 0.05 * held_observations(train, 200).reshape(-1, mean.shape[1]).std(axis=0)
    sigma = np.maximum(std, np.maximum(floor, 1e-6))
    probe = episodes(seed=5, n=1)[0]
    expected = np.max(np.abs(probe.obs - mean[:len(probe.obs)]) / sigma[:len(probe.obs)], axis=1)
    raw = detector.module(torch.as_tensor(probe.obs)[None], torch.as_tensor(probe.act)[None],
                          torch.tensor([len(probe.obs)]))[0].numpy()
    np.testing.assert_allclose(raw, expected, rtol=1e-4)
    np.testing.assert_allclose(detector.score_prefixes(probe), np.maximum.accumulate(expected),
                               rtol=1e-4)


def test_phase_novelty_of_a_banked_demonstration_is_zero_and_grows_when_out_of_phase(demos):
    train, _ = demos
    # one neighbour, and every demonstration step in its step's bank
    detector = make_detector("phase_novelty", neighbours=1, bank_size=4096, pool=0)
    detector.fit(train, train[:4], seed=0)
    demo = train[0]
    raw = detector.module(torch.as_tensor(demo.obs)[None], torch.as_tensor(demo.act)[None],
                          torch.tensor([len(demo.obs)]))[0]
    assert float(raw.abs().max()) < 1e-3
    # the same steps replayed 30 steps late are states no demonstration had at those steps
    late = type(demo)(np.concatenate([np.repeat(demo.obs[:1], 30, 0), demo.obs]),
                      np.concatenate([np.repeat(demo.act[:1], 30, 0), demo.act]))
    shifted = detector.module(torch.as_tensor(late.obs)[None], torch.as_tensor(late.act)[None],
                              torch.tensor([len(late.obs)]))[0]
    assert float(shifted[30:].mean()) > 10 * float(raw.mean()) + 0.05


@pytest.mark.parametrize("kind", ["envelope", "phase_novelty"])
def test_the_same_step_scores_differently_at_another_point_of_the_episode(trained, kind):
    module = trained[kind].module
    demo = episodes(seed=7, n=1)[0]
    obs, act = torch.as_tensor(demo.obs)[None], torch.as_tensor(demo.act)[None]
    early = module.score_last(obs[:, :11], act[:, :11], torch.tensor([11]))
    # the same two last steps, presented as steps 39 and 40
    padded_obs = torch.cat([obs[:, :1].expand(1, 29, -1), obs[:, 9:11]], dim=1)
    padded_act = torch.cat([act[:, :1].expand(1, 29, -1), act[:, 9:11]], dim=1)
    late = module.score_last(padded_obs, padded_act, torch.tensor([31]))
    assert not torch.allclose(early, late, rtol=1e-3)


def test_envelope_false_stop_rate_holds_on_exchangeable_episodes():
    """Fit on demonstrations, calibrate on held-out ones at alpha, and new episodes from the same
    law are stopped at about alpha (conformal: at most alpha plus sampling)."""
    alpha, draws, rates = 0.1, 40, []
    for draw in range(draws):
        fit, calibration_set, test = (episodes(seed=1000 + 3 * draw + i, n=n)
                                      for i, n in enumerate((30, 40, 60)))
        detector = make_detector("envelope")
        detector.fit(fit, fit[:4], seed=draw)
        calibration = functional_conformal(
            score_episodes(detector.module, calibration_set, "running_max"), alpha, 200,
            "demonstrations", seed=draw)
        scores = score_episodes(detector.module, test, "running_max")
        rates.append(np.mean(stop_steps(scores, calibration.thresholds) >= 0))
    expected = 1 - math.ceil(21 * (1 - alpha)) / 21  # 20 conformal episodes
    slack = 3 * np.std(rates) / np.sqrt(draws)
    assert np.mean(rates) <= alpha + slack
    assert abs(np.mean(rates) - expected) <= slack + 0.02


@pytest.mark.parametrize("kind", ["envelope", "phase_novelty"])
def test_the_envelope_and_novelty_stop_a_planted_drift_and_not_the_normal_episodes(trained, kind):
    normal = episodes(seed=11, n=20)
    drifting = episodes(seed=12, n=20, anomalous=True)
    detector = trained[kind]
    finals_normal = [s[-1] for s in score_episodes(detector.module, normal, "running_max")]
    finals_drift = [s[-1] for s in score_episodes(detector.module, drifting, "running_max")]
    assert np.median(finals_drift) > 2 * np.max(finals_normal)

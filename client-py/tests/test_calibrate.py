"""Functional conformal thresholds keep the false-stop rate at alpha on exchangeable successes,
refuse too few episodes, and land in the bundle's manifest."""

import math

import numpy as np
import pytest
from synthetic_episodes import episodes

from policystop.bundle import load_bundle, read_manifest
from policystop.calibrate import (CalibrationError, band, calibrate_bundle, false_stop_probability,
                                  functional_conformal, min_conformal_episodes)
from policystop.evaluate import false_stop_bound
from policystop.metrics import stop_steps

HORIZON = 200


def successful_scores(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Exchangeable score curves: random length, a per-episode level, a drifting running max."""
    curves = []
    for _ in range(n):
        length = int(rng.integers(40, HORIZON + 1))
        walk = rng.normal(0.0, 0.3, length).cumsum() + rng.normal(0, 1) + np.linspace(0, 3, length)
        curves.append(np.maximum.accumulate(walk))
    return curves


def test_false_stop_rate_is_alpha_over_repeated_draws():
    rng = np.random.default_rng(0)
    alpha, n_total, draws = 0.1, 40, 300  # 20 band + 20 conformal episodes per draw
    rates = []
    for draw in range(draws):
        calibration = functional_conformal(successful_scores(rng, n_total), alpha, HORIZON,
                                           "demonstrations", seed=draw)
        test = successful_scores(rng, 100)
        rates.append(np.mean(stop_steps(test, calibration.thresholds) >= 0))
    # conformal: E[rate] = 1 - ceil((n+1)(1-alpha))/(n+1) = 2/21 for n = 20,
    # which lies in [alpha - 1/(n+1), alpha]: neither too many stops nor needlessly few
    expected = 1 - math.ceil(21 * (1 - alpha)) / 21
    assert false_stop_probability(20, alpha).mean() == pytest.approx(expected)
    slack = 3 * np.std(rates) / np.sqrt(draws)
    assert np.mean(rates) <= alpha + slack
    assert abs(np.mean(rates) - expected) <= slack + 0.005


def test_thresholds_vary_with_the_step_and_cover_the_horizon():
    rng = np.random.default_rng(1)
    calibration = functional_conformal(successful_scores(rng, 60), 0.05, HORIZON, "rollouts")
    thresholds = np.array(calibration.thresholds)
    assert thresholds.shape == (HORIZON,) and np.isfinite(thresholds).all()
    assert thresholds[150] > thresholds[10]  # the scores drift up: so does the band
    assert (calibration.method, calibration.source, calibration.n_episodes) == (
        "functional_conformal", "rollouts", 60)


def test_band_holds_a_finished_episodes_final_score():
    """A success that ended still counts in mu_t, sigma_t with its final score, so late steps
    do not rest on the few slowest episodes."""
    mu, sigma = band([np.array([1.0, 2.0, 3.0]), np.array([5.0]), np.array([0.0, 4.0])], 4)
    np.testing.assert_allclose(mu, [2.0, 11 / 3, 4.0, 4.0])
    np.testing.assert_allclose(sigma[3], np.std([3.0, 5.0, 4.0], ddof=1))


def test_refuses_fewer_episodes_than_alpha_allows():
    assert min_conformal_episodes(0.05) == 19 and min_conformal_episodes(0.1) == 9
    rng = np.random.default_rng(2)
    with pytest.raises(CalibrationError, match="needs >= 19 conformal episodes.*at least 37"):
        functional_conformal(successful_scores(rng, 36), 0.05, HORIZON, "demonstrations")
    functional_conformal(successful_scores(rng, 37), 0.05, HORIZON, "demonstrations")  # 18 + 19
    with pytest.raises(CalibrationError, match="source"):
        functional_conformal(successful_scores(rng, 38), 0.05, HORIZON, "test_set")


def test_calibrate_bundle_writes_the_manifest(trained, tmp_path):
    directory = trained["mlp_ensemble"].export(tmp_path / "mlp_ensemble")
    held_out = episodes(seed=9, n=20)
    calibration = calibrate_bundle(directory, held_out, alpha=0.2, source="demonstrations")
    manifest = read_manifest(directory)
    assert manifest.calibration == calibration and len(calibration.thresholds) == HORIZON
    load_bundle(directory)  # the module hash still matches
    # held-out successes are mostly not stopped at their own thresholds
    scores = [trained["mlp_ensemble"].score_prefixes(e) for e in held_out]
    assert np.mean(stop_steps(scores, calibration.thresholds) >= 0) <= 0.5


def test_false_stop_bound_covers_the_spread_of_calibration_and_test_samples():
    """Over repeated calibrations, a test set's wrongly stopped share exceeds the deployed bound
    about 2.5 % of the time; the test-sample-only (binomial) bound is exceeded far more often,
    because 20 conformal episodes leave the thresholds themselves uncertain."""
    rng = np.random.default_rng(1)
    alpha, n_total, n_test, draws = 0.1, 40, 100, 400
    rates = []
    for draw in range(draws):
        calibration = functional_conformal(successful_scores(rng, n_total), alpha, HORIZON,
                                           "rollouts", seed=draw)
        test = successful_scores(rng, n_test)
        rates.append(np.mean(stop_steps(test, calibration.thresholds) >= 0))
    assert calibration.n_conformal == 20
    bound = false_stop_bound(alpha, n_test, calibration.n_conformal)
    test_only = false_stop_bound(alpha, n_test, None)
    assert bound > test_only
    assert np.mean(np.array(rates) > bound) <= 0.05
    assert np.mean(np.array(rates) > test_only) >= 0.08

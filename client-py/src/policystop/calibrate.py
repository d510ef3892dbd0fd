"""Per-step stop thresholds by functional conformal prediction (as in FAIL-Detect and SAFE).

From n_total held-out *successful* episodes (held-out demonstrations, fully offline, or successful
policy rollouts disjoint from the test set), split at random (seeded) into
- a band part: mu_t and sigma_t = mean and std of the aggregated prefix scores at step t, and
- a conformal part of n episodes: nonconformity r_i = max_t (s_t - mu_t) / sigma_t,
h = the ceil((n+1)(1-alpha))-th smallest r_i, and thr_t = mu_t + h * sigma_t.
Under exchangeability a new successful episode crosses its thresholds (gets stopped) with
probability <= alpha. That needs ceil((n+1)(1-alpha)) <= n, i.e. n >= 1/alpha - 1.

Episodes shorter than the horizon (a success ends the episode): in the conformal part an episode
contributes only the steps it has; its r_i is the max over its own steps, exactly the event
"stopped while it ran", so the guarantee holds. In the band part a finished episode holds its
final score to the horizon, as the evaluation protocol scores a normal episode shorter than a
milestone. Counting only the band episodes still running at t would make mu_t and sigma_t
rest on the few slowest successes late in an episode, where one success's jump spikes the
threshold of its step. The band is only the thresholds' shape, fitted on episodes apart from the conformal part, so holding
changes no guarantee. sigma_t is floored at 1e-3 x its median over steps so that a step where all
scores agree cannot make every threshold infinite.

A combination bundle (`detectors.combination`, kind `either`: detector OR partner) is calibrated
by the alpha split (`calibrate_alpha_split`): each component gets functional conformal thresholds
at alpha/2 on the same episodes, so by the union bound a new success is stopped with probability
<= alpha/2 + alpha/2.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
from collections.abc import Sequence

import numpy as np
import torch
from scipy.stats import beta, betabinom, binom

from policystop.bundle import (CALIBRATION_SOURCES, Calibration, Manifest, load_bundle,
                               set_calibration, write_bundle)
from policystop.detectors import combination
from policystop.detectors.base import score_episodes
from policystop.detectors.common import Trajectory

METHOD = "functional_conformal"
ALPHA_SPLIT = "alpha_split"  # a combination's calibration: its components' at alpha/2 each
SIGMA_FLOOR = 1e-3  # relative to the median sigma over steps


class CalibrationError(ValueError):
    """Calibration asked for what its episodes cannot give."""


def min_conformal_episodes(alpha: float) -> int:
    """The smallest n with conformal_rank(n, alpha) <= n."""
    return math.ceil(1.0 / alpha - 1.0 - 1e-9)


def conformal_rank(n_conformal: int, alpha: float) -> int:
    """k: the thresholds sit at the k-th smallest of the n conformal residuals."""
    return math.ceil((n_conformal + 1) * (1 - alpha))


def false_stop_probability(n_conformal: int, alpha: float):
    """The distribution (scipy, frozen) of the chance that a new exchangeable success crosses the
    thresholds, over the draw of the n conformal episodes: Beta(n + 1 - k, k), k the rank. Its
    mean 1 - k / (n + 1) is at most alpha; its spread is what a small calibration set costs."""
    k = conformal_rank(n_conformal, alpha)
    return beta(n_conformal + 1 - k, k)


def false_stop_limit(alpha: float, n_successes: int, n_conformal: int | None,
                     quantile: float = 0.975) -> int:
    """The `quantile` of how many of `n_successes` new successes, exchangeable with the
    calibration episodes, the thresholds stop.

    Both samples vary: a new success crosses the thresholds with the chance
    `false_stop_probability` (Beta(n + 1 - k, k)), so the count is beta-binomial. Counting the
    test sample alone (binomial at alpha) understates the spread when n is small: at n = 25,
    alpha 0.05 and 87 successes the limit is 13, where the binomial one is 9. A bundle that does
    not state n falls back to that binomial limit."""
    if n_conformal:
        chance = false_stop_probability(n_conformal, alpha)
        return int(betabinom.ppf(quantile, n_successes, *chance.args))
    return int(binom.ppf(quantile, n_successes, alpha))


def split_sizes(n_total: int, band_fraction: float) -> tuple[int, int]:
    """(band, conformal) episode counts; the conformal part gets the rounding."""
    n_band = int(band_fraction * n_total)
    return n_band, n_total - n_band


def band(episode_scores: Sequence[np.ndarray], horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """mu_t, sigma_t [horizon] over all band episodes, each holding its final score (module doc)."""
    held = np.empty((len(episode_scores), horizon))
    for i, scores in enumerate(episode_scores):
        n = min(len(scores), horizon)
        held[i, :n] = scores[:n]
        held[i, n:] = scores[n - 1]
    mu, sigma = held.mean(axis=0), held.std(axis=0, ddof=1)
    floor = max(SIGMA_FLOOR * float(np.median(sigma)), 1e-12)
    return mu, np.maximum(sigma, floor)


def nonconformity(episode_scores: Sequence[np.ndarray], mu: np.ndarray,
                  sigma: np.ndarray) -> np.ndarray:
    """[n] max over each episode's own steps of (s_t - mu_t) / sigma_t."""
    horizon = len(mu)
    return np.array([np.max((s[:horizon] - mu[:len(s)]) / sigma[:len(s)]) for s in episode_scores])


def conformal_first_split(n_total: int, alpha: float, band_fraction: float) -> tuple[int, int]:
    """(band, conformal) counts: `split_sizes`, unless that leaves the conformal part fewer
    episodes than alpha needs; then the band gives them up, down to its least of 2. The sizes
    depend on n and alpha only, never on the scores, so the guarantee is unchanged; a smaller
    band only makes the thresholds' shape noisier."""
    n_band, n_conformal = split_sizes(n_total, band_fraction)
    needed = min_conformal_episodes(alpha)
    if n_conformal < needed:
        n_band = max(2, n_total - needed)
    return n_band, n_total - n_band


def functional_conformal(episode_scores: Sequence[np.ndarray], alpha: float, horizon: int,
                         source: str, band_fraction: float = 0.5, seed: int = 0,
                         n_band: int | None = None) -> Calibration:
    """Thresholds [horizon] from aggregated prefix scores of held-out successful episodes.
    `n_band` (optional) sets the band's episode count instead of `band_fraction`."""
    if source not in CALIBRATION_SOURCES:
        raise CalibrationError(f"source {source!r} not in {CALIBRATION_SOURCES}")
    if not 0.0 < alpha < 1.0:
        raise CalibrationError(f"alpha {alpha} outside (0, 1)")
    n_total = len(episode_scores)
    if n_band is None:
        n_band, n_conformal = split_sizes(n_total, band_fraction)
        sizes = lambda n: split_sizes(n, band_fraction)  # noqa: E731
        split = f"split {band_fraction:.2f}"
    else:
        n_conformal = n_total - n_band
        sizes = lambda n: (n_band, n - n_band)  # noqa: E731
        split = f"with a band of {n_band}"
    needed = min_conformal_episodes(alpha)
    if n_band < 2 or n_conformal < needed:
        enough = next(n for n in itertools.count(n_total + 1)
                      if sizes(n)[0] >= 2 and sizes(n)[1] >= needed)
        raise CalibrationError(
            f"alpha={alpha} needs >= {needed} conformal episodes (n >= 1/alpha - 1) and >= 2 for "
            f"the band; {n_total} episodes {split} give {n_band} band + "
            f"{n_conformal} conformal. Provide at least {enough} episodes or raise alpha.")
    order = np.random.default_rng(seed).permutation(n_total)
    mu, sigma = band([episode_scores[i] for i in order[:n_band]], horizon)
    residuals = np.sort(nonconformity([episode_scores[i] for i in order[n_band:]], mu, sigma))
    h = residuals[conformal_rank(n_conformal, alpha) - 1]
    thresholds = mu + h * sigma
    return Calibration(method=METHOD, alpha=alpha, n_episodes=n_total, source=source,
                       thresholds=[float(x) for x in thresholds], n_conformal=n_conformal)


def calibrate_bundle(directory: str | os.PathLike, episodes: Sequence[Trajectory], alpha: float,
                     source: str, band_fraction: float = 0.5, seed: int = 0) -> Calibration:
    """Scores `episodes` with the bundle's exported module (as the server will), calibrates, and
    writes the calibration into the bundle's manifest."""
    module, manifest = load_bundle(directory)
    if manifest.kind == combination.KIND:
        return calibrate_alpha_split(directory, module, manifest, episodes, alpha, source,
                                     band_fraction, seed)
    scores = score_episodes(module, episodes, manifest.aggregation, manifest.max_horizon,
                            plan_steps=manifest.plan_steps, n_sensors=len(manifest.sensors))
    calibration = functional_conformal(scores, alpha, manifest.max_horizon, source,
                                       band_fraction, seed)
    set_calibration(directory, calibration)
    return calibration


def alpha_split(component_scores: Sequence[Sequence[np.ndarray]], alpha: float, horizon: int,
                source: str, band_fraction: float = 0.5, seed: int = 0) -> list[Calibration]:
    """Each component's functional conformal calibration at alpha/2 on the same episodes' scores
    (its own seeded split: seed, seed + 1, ...), the band giving up episodes where the default
    split leaves too few conformal ones (`conformal_first_split`)."""
    half = alpha / 2
    calibrations = []
    for i, scores in enumerate(component_scores):
        n_band, _ = conformal_first_split(len(scores), half, band_fraction)
        calibrations.append(functional_conformal(scores, half, horizon, source, band_fraction,
                                                 seed + i, n_band=n_band))
    return calibrations


def calibrate_alpha_split(directory: str | os.PathLike, module, manifest: Manifest,
                          episodes: Sequence[Trajectory], alpha: float, source: str,
                          band_fraction: float = 0.5, seed: int = 0) -> Calibration:
    """A combination bundle: each component gets functional conformal thresholds at alpha/2 on
    the same `episodes` (its own seeded split: seed, seed + 1), written into the module's buffers
    `thresholds_a`, `thresholds_b`; the module is saved again (so `module_sha256` changes) and the
    manifest's calibration holds alpha with thresholds all 0 (the module's score is > 0 exactly
    where a component would stop). The components' calibrations are recorded under `training`.

    Union bound: P(a new success is stopped) <= P(a stops it) + P(b stops it) <= alpha/2 + alpha/2.
    At alpha/2 a component needs twice the conformal episodes (>= 2/alpha - 1), so where the
    default split leaves fewer the band gives them up (`conformal_first_split`)."""
    scores = combination.component_scores(module, list(episodes), manifest.max_horizon,
                                          manifest.plan_steps, len(manifest.sensors))
    components = manifest.training.get("components")
    if not isinstance(components, list) or len(components) != len(scores):
        raise CalibrationError(f"{directory}: a combination's manifest must list its "
                               f"{len(scores)} components under training.components")
    calibrations = alpha_split(scores, alpha, manifest.max_horizon, source, band_fraction, seed)
    with torch.no_grad():
        for name, calibration in zip(("thresholds_a", "thresholds_b"), calibrations):
            getattr(module, name).copy_(torch.tensor(calibration.thresholds, dtype=torch.float32))
    for i, (entry, calibration) in enumerate(zip(components, calibrations)):
        entry["calibration"] = {**dataclasses.asdict(calibration), "seed": seed + i}
    # No n_conformal: it states how many episodes set *one* conformal quantile, whose
    # beta-binomial false-stop spread (false_stop_probability) does not describe a union of two;
    # the components' own n_conformal are under training.components.
    manifest.calibration = Calibration(method=ALPHA_SPLIT, alpha=alpha, n_episodes=len(episodes),
                                       source=source, thresholds=[0.0] * manifest.max_horizon)
    write_bundle(directory, module, manifest)
    return manifest.calibration

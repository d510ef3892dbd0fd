"""The physical envelope: how far any observed quantity is from the demonstrations at that step.

For each observation feature j (the force on the person included) and step t, the demonstrations
give a mean mu[t, j] and a spread sigma[t, j], pooled over the steps within `pool` of t so that a
few demonstrations still give a steady estimate. The raw score of step t is the largest
standardised deviation max_j |obs[t, j] - mu[t, j]| / sigma[t, j]; the server keeps its running
max, and calibration (functional conformal on held-out demonstrations) turns that into a
time-varying bound that stops the robot as soon as any feature leaves it.

It is the baseline a detector must beat to be worth its complexity: no learned model, every stop
explained by one feature at one step. A demonstration that has ended holds its last observation
for the later steps' statistics, as the calibration band does with scores; without it the last
steps would rest on the few slowest demonstrations.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import FeatureScaler, Trajectory
from policystop.detectors.time_indexed import TimeIndexedScorer, validation_record


@dataclasses.dataclass
class EnvelopeConfig(DetectorConfig):
    pool: int = 5  # steps either side of t that share t's statistics
    # sigma[t, j] >= this share of feature j's spread over all steps: a feature that happens to
    # be constant at one step must not make every deviation there infinite
    min_sigma_share: float = 0.05


class EnvelopeScorer(TimeIndexedScorer):
    def __init__(self, scaler: FeatureScaler, mean: torch.Tensor, inv_sigma: torch.Tensor):
        super().__init__(scaler, window=1, horizon=mean.shape[0])
        self.register_buffer("mean", mean.float())
        self.register_buffer("inv_sigma", inv_sigma.float())

    def deviations(self, obs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Standardised deviation of every feature [N, Do] of obs [N, Do] at steps t [N]."""
        t = t.clamp(0, self.horizon - 1)
        return (obs - self.mean[t]).abs() * self.inv_sigma[t]

    def step_scores(self, obs: torch.Tensor, act: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.deviations(obs[:, -1], t).max(dim=1).values


def held_observations(episodes: list[Trajectory], horizon: int) -> np.ndarray:
    """[E, horizon, Do]: each episode's observations, its last one held to the horizon."""
    held = np.empty((len(episodes), horizon, episodes[0].obs.shape[1]), dtype=np.float64)
    for i, e in enumerate(episodes):
        n = min(len(e.obs), horizon)
        held[i, :n] = e.obs[:n]
        held[i, n:] = e.obs[n - 1]
    return held


def pooled_statistics(held: np.ndarray, pool: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std [horizon, Do] over the episodes and the steps within `pool` of each step."""
    horizon = held.shape[1]
    mean, std = np.empty(held.shape[1:]), np.empty(held.shape[1:])
    for t in range(horizon):
        rows = held[:, max(0, t - pool):t + pool + 1].reshape(-1, held.shape[2])
        mean[t], std[t] = rows.mean(axis=0), rows.std(axis=0)
    return mean, std


def envelope_band(episodes: list[Trajectory], horizon: int, pool: int, min_sigma_share: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(held observations [E, horizon, Do], mean and sigma [horizon, Do]): the band the envelope
    scores against, sigma floored at `min_sigma_share` of each feature's spread over all steps."""
    held = held_observations(episodes, horizon)
    mean, std = pooled_statistics(held, pool)
    floor = np.maximum(min_sigma_share * held.reshape(-1, held.shape[2]).std(axis=0), 1e-6)
    return held, mean, np.maximum(std, floor)


class EnvelopeDetector(Detector):
    kind = "envelope"
    aggregation = "running_max"
    config_class = EnvelopeConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> EnvelopeScorer:
        cfg: EnvelopeConfig = self.config
        _, mean, sigma = envelope_band(train, cfg.horizon, cfg.pool, cfg.min_sigma_share)
        scorer = EnvelopeScorer(FeatureScaler.standard(train), torch.as_tensor(mean),
                                torch.as_tensor(1.0 / sigma))
        self.training_info.update(validation_record(scorer, val, self.aggregation))
        return scorer

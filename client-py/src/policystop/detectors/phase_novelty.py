"""Phase-conditioned novelty: distance to the nearest demonstration step at the same point of the task.

None of the paper's six. A step is described by z_t = (state, state change, action), scaled by
the demonstrations; the score of step t is the mean distance from z_t to its `neighbours` nearest
demonstration steps among those taken within `pool` steps of t. A policy drifting out of
distribution shows as a state (or a motion, or a command) that no demonstration had at that
point of the episode, which a model of the next state may still predict well: a stall near the
goal is a normal state at step 60 and a novel one at step 150, and a spoon pressing the face
moves the force column away from every demonstration before the force reaches a harmful level.

It is trained without failure labels (the bank is demonstration steps only), its per-step cost is
flat (one bank of `bank_size` rows per step, whatever t), and it streams through `score_step`
from the last two steps. A demonstration that has ended holds its last step for later steps, as
the envelope and the calibration band do.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import FeatureScaler, Trajectory, seed_everything
from policystop.detectors.envelope import held_observations
from policystop.detectors.time_indexed import TimeIndexedScorer, validation_record


@dataclasses.dataclass
class PhaseNoveltyConfig(DetectorConfig):
    pool: int = 5  # demonstration steps within this many steps of t form t's bank
    bank_size: int = 256  # rows kept per step (a seeded sample when more are available)
    neighbours: int = 5
    # parts of z_t beside the scaled state (variants are compared on validation data)
    motion: bool = True
    action: bool = True


class PhaseNoveltyScorer(TimeIndexedScorer):
    def __init__(self, scaler: FeatureScaler, delta_scale: torch.Tensor, bank: torch.Tensor,
                 neighbours: int, motion: bool, action: bool):
        super().__init__(scaler, window=2, horizon=bank.shape[0])
        self.register_buffer("delta_scale", delta_scale.float())
        self.register_buffer("bank", bank.float())  # [horizon, bank_size, F]
        self.neighbours = neighbours
        self.motion = motion
        self.action = action

    def features(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """obs/act [N, 2, *] (the step before, the step) -> z [N, F]."""
        obs_n, act_n = self.scaler(obs, act)
        parts = [obs_n[:, 1]]
        if self.motion:
            parts.append((obs[:, 1] - obs[:, 0]) / self.delta_scale)
        if self.action:
            parts.append(act_n[:, 1])
        return torch.cat(parts, dim=1)

    def step_scores(self, obs: torch.Tensor, act: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        z = self.features(obs, act)
        bank = self.bank[t.clamp(0, self.horizon - 1)]  # [N, K, F]
        squared = (bank - z[:, None, :]).pow(2).sum(dim=2)
        nearest = torch.topk(squared, self.neighbours, dim=1, largest=False).values
        return nearest.clamp_min(0.0).sqrt().mean(dim=1) / (z.shape[1] ** 0.5)


def step_features(episodes: list[Trajectory], horizon: int, scaler: FeatureScaler,
                  delta_scale: np.ndarray, motion: bool, action: bool) -> np.ndarray:
    """[E, horizon, F]: z_t of every demonstration step, the last step held to the horizon
    (a held step has no motion and repeats its last action)."""
    held = held_observations(episodes, horizon)
    act = np.empty((len(episodes), horizon, episodes[0].act.shape[1]))
    for i, e in enumerate(episodes):
        n = min(len(e.act), horizon)
        act[i, :n], act[i, n:] = e.act[:n], e.act[n - 1]
    previous = np.concatenate([held[:, :1], held[:, :-1]], axis=1)
    with torch.no_grad():
        obs_n, act_n = scaler(torch.as_tensor(held, dtype=torch.float32),
                              torch.as_tensor(act, dtype=torch.float32))
    parts = [obs_n.numpy()]
    if motion:
        parts.append((held - previous) / delta_scale)
    if action:
        parts.append(act_n.numpy())
    return np.concatenate(parts, axis=2)


def step_banks(features: np.ndarray, pool: int, bank_size: int,
               rng: np.random.Generator) -> np.ndarray:
    """[horizon, bank_size, F]: for each step, demonstration steps within `pool` of it, a seeded
    sample of `bank_size` when more are available and repeated rows when fewer (a repeat changes
    no nearest distance)."""
    horizon = features.shape[1]
    banks = np.empty((horizon, bank_size, features.shape[2]))
    for t in range(horizon):
        rows = features[:, max(0, t - pool):t + pool + 1].reshape(-1, features.shape[2])
        pick = (rng.choice(len(rows), bank_size, replace=False) if len(rows) >= bank_size
                else np.resize(np.arange(len(rows)), bank_size))
        banks[t] = rows[pick]
    return banks


class PhaseNoveltyDetector(Detector):
    kind = "phase_novelty"
    aggregation = "running_max"
    config_class = PhaseNoveltyConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> PhaseNoveltyScorer:
        cfg: PhaseNoveltyConfig = self.config
        seed_everything(seed)
        scaler = FeatureScaler.standard(train)
        deltas = np.concatenate([np.diff(e.obs, axis=0) for e in train if len(e.obs) > 1])
        delta_scale = np.maximum(deltas.std(axis=0), 1e-4)
        features = step_features(train, cfg.horizon, scaler, delta_scale, cfg.motion, cfg.action)
        bank = step_banks(features, cfg.pool, cfg.bank_size, np.random.default_rng(seed))
        neighbours = min(cfg.neighbours, cfg.bank_size)
        scorer = PhaseNoveltyScorer(scaler, torch.as_tensor(delta_scale), torch.as_tensor(bank),
                                    neighbours, cfg.motion, cfg.action)
        self.training_info.update(validation_record(scorer, val, self.aggregation))
        return scorer

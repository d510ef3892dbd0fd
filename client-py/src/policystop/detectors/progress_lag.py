"""Progress lag: how much of the task is still to do at step t, estimated from what the robot did.

None of the paper's six, and the kind for failures that hurt nobody and only run out of time. On
Bed Bathing and Scratch Itch most failures are slow progress: the policy wipes or scratches, only
too slowly, and runs to the 200-step limit at about two thirds of the task; nothing about any
single step is abnormal (docs/results/stop-before-harm.md), so a density, a predictor or an
envelope of the states sees a normal episode until its end. What differs is the rate: how much
of the task each step gets done.

The kind learns that rate. A step's increment of the task's progress is estimated by
`members` small networks (averaged) from the observation, its change since the step before and
the action that caused the change; the estimate after step t is the running sum of the
increments, carried as one float of stream state, so a step costs one MLP pass whatever t. The
score of step t is the estimated share still to do, 1 - sum (unclamped: an estimate past the end
or below the start still ranks rollouts, where a clamp would tie them), and aggregation is
instantaneous: calibration compares it, step by step, with what the policy's safe successes had
left at that step (functional conformal: mu_t + h sigma_t), so a rollout is stopped when it
falls further behind its successes than they spread. No clock is in the score itself: a stall is
scored by the progress it lacks, not by the steps it took.

Scored as the **rate** instead (`score="rate"`), step t gets minus the sum divided by the steps
since the sum first passed `start_at` (plus a smoothing count), and 0 before: how fast the task
goes once it has begun. The step it began is a second float of stream state. A success that took
long to reach the arm and then wiped briskly is then not behind, and a rollout that has not begun
when the successes have scores as the slowest of all.

It is trained without failure labels. Its targets are the env's `progress` signal (the task's own
[0, 1] measure: share of the arm wiped, scratches made) recorded by unlabelled policy rollouts on
seeds of their own (the benchmark's `rollout-dynamics` stage), as the force forecast learns the
safety margin from their safety signals; their success, failure and unsafe labels are never read,
and the demonstrations, which record no signals, only give the feature scaling. At run time it
reads only the observation and action, like the six.

The loss is the squared error of the running sum against the recorded progress at every step,
so the increments learn what moves the task on (a scratch at the itch, a wipe over new skin)
and no drift accumulates unnoticed; the epoch is selected on held-out rollouts.
"""

from __future__ import annotations

import dataclasses
from typing import Tuple

import numpy as np
import torch
from torch import nn

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import (BestOnValidation, FeatureScaler, Trajectory, adamw,
                                         scaled_epochs, seed_everything, split_train_val)
from policystop.detectors.mlp_ensemble import EnsembleMLP

PROGRESS_SIGNAL = "progress"
SCORES = ("lag", "rate")


def check_score(score: str) -> None:
    if score not in SCORES:
        raise ValueError(f"progress_lag score {score!r} is neither 'lag' nor 'rate'")


@dataclasses.dataclass
class ProgressLagConfig(DetectorConfig):
    members: int = 3  # increment networks averaged, each with its own initialisation
    hidden: int = 128
    layers: int = 2
    # the embedded default's epochs_scale 0.1 gives 200
    epochs: int = 2000
    lr: float = 1e-3
    weight_decay: float = 1e-5
    batch_episodes: int = 32  # rollouts per minibatch (the loss runs along whole episodes)
    # what the estimate is scored as: "lag", the share still to do at step t (1 - sum); or
    # "rate", the progress per step since the sum first passed `start_at`, negated so that slower
    # scores higher (0 before it starts). The rate leaves out how long the approach took, which
    # varies between successes as much as between a success and a failure: on Bed Bathing's
    # validation rollouts it stops more failures before step 100 at the same false stops
    # (docs/results/stop-before-harm.md, "The rate since the task began")
    score: str = "lag"
    start_at: float = 0.05
    rate_smoothing: float = 10.0  # steps added to the time since the start (a rate over 1 step is noise)

    def __post_init__(self) -> None:
        check_score(self.score)   # refused before a fit, not after it


def progress_rate(total: torch.Tensor, started: torch.Tensor, t: torch.Tensor, start_at: float,
                  smoothing: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """The rate score of step t [B] from the progress summed after it (float32 [B]) and the step
    the sum first passed `start_at`, plus one (float32 [B], 0 while it has not):
    (minus the sum over the steps since then plus `smoothing`, or 0 before; the new `started`)."""
    started = torch.where((started == 0) & (total > start_at), (t + 1).to(torch.float32), started)
    elapsed = t.double() - (started.double() - 1.0) + smoothing
    score = torch.where(started > 0, -(total.double() / elapsed),
                        torch.zeros_like(elapsed)).float()
    return score, started


class ProgressLagScorer(nn.Module):
    """Scores in float64 (the increments are small and summed over up to 200 steps: a step alone
    and a whole episode run the network on different shapes, whose float32 kernels differ); the
    carried sum is rounded to float32 after every step in both paths, as the server stores it."""

    def __init__(self, scaler: FeatureScaler, model: EnsembleMLP, delta_scale: torch.Tensor,
                 horizon: int, score: str = "lag", start_at: float = 0.05,
                 rate_smoothing: float = 10.0):
        super().__init__()
        check_score(score)
        self.scaler = scaler
        self.model = model.double()
        self.horizon = horizon
        self.rate = score == "rate"
        self.start_at = float(start_at)
        self.rate_smoothing = float(rate_smoothing)
        self.register_buffer("delta_scale", delta_scale.double())

    def increments(self, before: torch.Tensor, now: torch.Tensor,
                   action: torch.Tensor) -> torch.Tensor:
        """The progress the action made [N], in float64: obs before it and after it [N, Do],
        the action [N, Da]."""
        obs_n, act_n = self.scaler(now, action)
        x = torch.cat([obs_n.double(), (now.double() - before.double()) / self.delta_scale,
                       act_n.double()], dim=1)
        return self.model(x.unsqueeze(0).expand(self.model.members, -1, -1)).mean(dim=0)

    def forward(self, obs: torch.Tensor, act: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        batch, steps = obs.shape[0], obs.shape[1]
        first = 0.0 if self.rate else 1.0  # nothing done yet: no rate, the whole task left
        scores = torch.full((batch, steps), first, dtype=torch.float32, device=obs.device)
        if steps < 2:
            return scores
        gained = self.increments(obs[:, :-1].reshape(batch * (steps - 1), -1),
                                 obs[:, 1:].reshape(batch * (steps - 1), -1),
                                 act[:, :-1].reshape(batch * (steps - 1), -1))
        gained = gained.reshape(batch, steps - 1)
        total = torch.zeros(batch, dtype=torch.float32, device=obs.device)
        started = torch.zeros(batch, dtype=torch.float32, device=obs.device)
        step_index = torch.arange(steps, device=obs.device)
        for t in range(1, steps):
            total = (total.double() + gained[:, t - 1]).float()
            if self.rate:
                scores[:, t], started = progress_rate(total, started, step_index[t].expand(batch),
                                                      self.start_at, self.rate_smoothing)
            else:
                scores[:, t] = 1.0 - total
        return scores

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        scores = self.forward(obs, act, lengths)
        return scores.gather(1, (lengths - 1)[:, None])[:, 0]

    @torch.jit.export
    def stream_spec(self) -> Tuple[int, int]:
        """(steps `score_step` reads, state size): the step and the one before; the sum, and for
        the rate the step it started (plus one)."""
        return 2, (2 if self.rate else 1)

    @torch.jit.export
    def score_step(self, state: torch.Tensor, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """obs/act [B, 2, *]: the step before and the step (row 0 is padding at k = 1, where
        nothing has been done yet)."""
        gained = self.increments(obs[:, 0], obs[:, 1], act[:, 0])
        gained = torch.where(lengths > 1, gained, torch.zeros_like(gained))
        total = (state[:, 0].double() + gained).float()
        if self.rate:
            score, started = progress_rate(total, state[:, 1], lengths - 1, self.start_at,
                                           self.rate_smoothing)
            return score, torch.stack([total, started], dim=1)
        return 1.0 - total, total[:, None]


def progress_samples(episodes: list[Trajectory]) -> list[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per episode with a recorded progress signal: obs before [T-1, Do], obs after [T-1, Do],
    the action between [T-1, Da] and the progress visible at the later step [T-1] (the signal
    after the action)."""
    samples = []
    for e in episodes:
        if e.signals is None or PROGRESS_SIGNAL not in e.signals or len(e.obs) < 2:
            continue
        obs = np.asarray(e.obs, dtype=np.float32)
        progress = np.asarray(e.signals[PROGRESS_SIGNAL], dtype=np.float64)
        samples.append((obs[:-1], obs[1:], np.asarray(e.act[:-1], dtype=np.float32),
                        progress[:-1]))
    return samples


def padded(samples) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                             torch.Tensor]:
    """Every episode of `samples` zero-padded to the longest: before, after [E, T, Do], action
    [E, T, Da], progress [E, T] and the mask of real steps [E, T]."""
    steps = max(len(sample[3]) for sample in samples)
    out = [torch.zeros(len(samples), steps, part.shape[1], dtype=torch.float32)
           for part in samples[0][:3]]
    target = torch.zeros(len(samples), steps, dtype=torch.float64)
    mask = torch.zeros(len(samples), steps, dtype=torch.float64)
    for n, sample in enumerate(samples):
        length = len(sample[3])
        for part, values in zip(out, sample[:3]):
            part[n, :length] = torch.as_tensor(values)
        target[n, :length] = torch.as_tensor(sample[3])
        mask[n, :length] = 1.0
    return out[0], out[1], out[2], target, mask


def minibatch(batch, rows: list[int]):
    """The episodes `rows` of a padded batch, cut to the longest of them."""
    steps = int(batch[4][rows].sum(dim=1).max())
    return tuple(part[rows][:, :steps] for part in batch)


def running_error(scorer: ProgressLagScorer, batch) -> torch.Tensor:
    """Mean squared error of the running sum of increments against the recorded progress."""
    before, after, action, target, mask = batch
    episodes, steps = target.shape
    gained = scorer.increments(before.reshape(episodes * steps, -1),
                               after.reshape(episodes * steps, -1),
                               action.reshape(episodes * steps, -1)).reshape(episodes, steps)
    error = (torch.cumsum(gained * mask, dim=1) - target) * mask
    return error.pow(2).sum() / mask.sum()


class ProgressLagDetector(Detector):
    kind = "progress_lag"
    aggregation = "instantaneous"
    config_class = ProgressLagConfig
    # its targets are the rollouts' progress signal, never their labels
    learns_dynamics = True
    requires_dynamics = True

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int
             ) -> ProgressLagScorer:
        cfg: ProgressLagConfig = self.config
        rollouts = [e for e in self.dynamics if e.signals is not None
                    and PROGRESS_SIGNAL in e.signals and len(e.obs) >= 2]
        if len(rollouts) < 2:
            raise ValueError(f"progress_lag learns the progress signal of unlabelled rollouts "
                             f"(--dynamics); {len(rollouts)} of {len(self.dynamics)} recorded it")
        fit_rollouts, held_rollouts = split_train_val(rollouts, 0.1, seed)
        scaler = FeatureScaler.standard(train)
        deltas = np.concatenate([np.diff(e.obs, axis=0) for e in train if len(e.obs) > 1])
        delta_scale = torch.as_tensor(np.maximum(deltas.std(axis=0), 1e-4))
        fit, held = progress_samples(fit_rollouts), progress_samples(held_rollouts)
        held_batch = padded(held)
        fit_batch = padded(fit)
        generator = seed_everything(seed)
        obs_dim, act_dim = train[0].obs.shape[1], train[0].act.shape[1]
        model = EnsembleMLP(cfg.members, 2 * obs_dim + act_dim, cfg.hidden, cfg.layers)
        scorer = ProgressLagScorer(scaler, model, delta_scale, cfg.horizon, cfg.score,
                                   cfg.start_at, cfg.rate_smoothing)
        optimiser = adamw(scorer.model.parameters(), cfg.lr, cfg.weight_decay)
        best = BestOnValidation(scorer.model)
        for epoch in range(scaled_epochs(cfg.epochs, cfg.epochs_scale)):
            scorer.train()
            order = torch.randperm(len(fit), generator=generator).tolist()
            for start in range(0, len(order), cfg.batch_episodes):
                rows = order[start:start + cfg.batch_episodes]
                loss = running_error(scorer, minibatch(fit_batch, rows))
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
            scorer.eval()
            with torch.no_grad():
                best.update(epoch, running_error(scorer, held_batch).item())
        best.restore()
        scorer.eval()
        self.training_info.update(best_epoch=best.best_epoch, best_val_loss=best.best_loss,
                                  n_fit_rollouts=len(fit), n_held_rollouts=len(held))
        return scorer

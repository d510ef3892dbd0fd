"""Pieces every detector shares: episodes, feature scaling, masking, batching, seeding, selection.

Masking convention (fixes the original's padding-before-normalisation mistake):
signals are scaled first, then every position a model must not see is set to zero and a mask
channel (1 = observed, 0 = masked) tells the model which zeros are data and which are padding.
A prefix of length k therefore looks exactly like an episode that ended after k steps.
"""

from __future__ import annotations

import copy
import random
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from policystop.data import MONITOR_SENSORS_KEY, PLANNED_ACTION_KEY
from policystop.horizon import MAX_EPISODE_STEPS



class Trajectory(NamedTuple):
    """One episode as detectors see it: obs[t] is the observation before act[t]; plan[t] is the
    policy's planned chunk at step t (act[t] first), where the episode recorded one; signals are
    the ground-truth safety signals after act[t] (`policy.labels.SAFETY_LIMITS`' keys) and the
    task's `progress`, where the episode recorded them (a rollout does, a demonstration does not).
    No detector reads signals at run time; a kind may learn to forecast them (`force_forecast`'s
    `safety_margin` target, `progress_lag`'s progress). sensors[t] are the monitor's sensor
    readings taken with obs[t] (`envs.MONITOR_SENSORS`), where the episode recorded them (a
    rollout of our own tasks does); a kind that reads them gets them at run time too
    (`Step.sensors`)."""

    obs: np.ndarray  # [T, obs_dim]
    act: np.ndarray  # [T, act_dim]
    plan: np.ndarray | None = None  # [T, H, act_dim]
    signals: Mapping[str, np.ndarray] | None = None  # name -> [T]
    sensors: np.ndarray | None = None  # [T, S]

    @classmethod
    def of(cls, episode) -> "Trajectory":
        """The trajectory of a stored episode (`policystop.data.Episode`), its plan and recorded
        signals included."""
        # here, not at the top: the policy package imports the diffusion stack (seconds)
        from policystop.policy.labels import SAFETY_LIMITS

        signals = ({name: np.asarray(episode.data[name])
                    for name in (*SAFETY_LIMITS, "progress") if name in episode.data}
                   if all(name in episode.data for name in SAFETY_LIMITS) else None)
        return cls(episode.state, episode.action, episode.data.get(PLANNED_ACTION_KEY), signals,
                   episode.data.get(MONITOR_SENSORS_KEY))


def planned_chunks(episode: Trajectory, steps: int) -> np.ndarray:
    """[T, steps, act_dim]: the first `steps` actions of each step's plan. An episode without a
    recorded plan (a demonstration) planned what it then did: its next actions, the last one held
    past its end."""
    if episode.plan is not None:
        plan = np.asarray(episode.plan)
        if plan.ndim != 3 or plan.shape[0] != len(episode.act) or plan.shape[1] < steps:
            raise ValueError(f"plan of shape {plan.shape} does not hold {steps} planned actions "
                             f"for each of {len(episode.act)} steps")
        return plan[:, :steps]
    act = np.asarray(episode.act)
    rows = np.minimum(np.arange(len(act))[:, None] + np.arange(steps)[None, :], len(act) - 1)
    return act[rows]


def seed_everything(seed: int) -> torch.Generator:
    """Seeds python, numpy and torch; returns a torch generator for the caller's own draws."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def split_train_val(episodes: Sequence[Trajectory], val_fraction: float,
                    seed: int) -> tuple[list[Trajectory], list[Trajectory]]:
    """A seeded random split of demonstrations; model selection only ever sees the val part."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction {val_fraction} outside (0, 1)")
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = max(1, int(round(val_fraction * len(episodes))))
    if n_val >= len(episodes):
        raise ValueError(f"{len(episodes)} episodes leave nothing to train on")
    return [episodes[i] for i in order[n_val:]], [episodes[i] for i in order[:n_val]]


def module_actions(episode: Trajectory, plan_steps: int = 0) -> np.ndarray:
    """The module contract's act rows (docs/bundle-format.md): the executed action, then, for a
    bundle that declares `plan_steps` H > 0, the step's plan of H actions flattened: [T, Da*(1+H)]."""
    act = np.asarray(episode.act, dtype=np.float32)
    if plan_steps == 0:
        return act
    plan = planned_chunks(episode, plan_steps).reshape(len(act), -1)
    return np.concatenate([act, plan.astype(np.float32)], axis=1)


def module_observations(episode: Trajectory, n_sensors: int = 0) -> np.ndarray:
    """The module contract's obs rows (docs/bundle-format.md): the observation, then, for a
    bundle that declares `n_sensors` S > 0 sensors, the step's sensor readings: [T, Do+S]."""
    obs = np.asarray(episode.obs, dtype=np.float32)
    if n_sensors == 0:
        return obs
    sensors = None if episode.sensors is None else np.asarray(episode.sensors, dtype=np.float32)
    if sensors is None or sensors.shape != (len(obs), n_sensors):
        raise ValueError(f"the module reads {n_sensors} sensor readings with each of "
                         f"{len(obs)} steps; the episode holds "
                         f"{'none' if sensors is None else f'an array of shape {sensors.shape}'}")
    return np.concatenate([obs, sensors], axis=1)


def pad_episodes(episodes: Sequence[Trajectory], horizon: int = MAX_EPISODE_STEPS,
                 plan_steps: int = 0, n_sensors: int = 0
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stacks episodes into zero-padded obs [E,H,Do+n_sensors], act [E,H,Da*(1+plan_steps)] (the
    module contract's rows, `module_observations`, `module_actions`) and lengths [E] (int64).

    Steps beyond `horizon` are dropped: the study's episodes never exceed 200 steps.
    """
    lengths = torch.tensor([min(len(e.obs), horizon) for e in episodes], dtype=torch.int64)
    if (lengths < 1).any():
        raise ValueError("empty episode")
    obs_width = episodes[0].obs.shape[1] + n_sensors
    act_width = episodes[0].act.shape[1] * (1 + plan_steps)
    obs = torch.zeros(len(episodes), horizon, obs_width)
    act = torch.zeros(len(episodes), horizon, act_width)
    for i, e in enumerate(episodes):
        n = int(lengths[i])
        obs[i, :n] = torch.as_tensor(module_observations(e, n_sensors)[:n])
        act[i, :n] = torch.as_tensor(module_actions(e, plan_steps)[:n])
    return obs, act, lengths


MIN_SCALE = 1e-4  # a feature constant in the demos must not divide by zero


class FeatureScaler(nn.Module):
    """(x - offset) / scale per feature of obs and act, with statistics from training demos only.

    Stored as buffers so the exported module carries its own normalisation.
    """

    def __init__(self, obs_offset: torch.Tensor, obs_scale: torch.Tensor,
                 act_offset: torch.Tensor, act_scale: torch.Tensor):
        super().__init__()
        self.register_buffer("obs_offset", obs_offset.float())
        self.register_buffer("obs_scale", obs_scale.float().clamp_min(MIN_SCALE))
        self.register_buffer("act_offset", act_offset.float())
        self.register_buffer("act_scale", act_scale.float().clamp_min(MIN_SCALE))

    @classmethod
    def standard(cls, episodes: Sequence[Trajectory]) -> "FeatureScaler":
        """Zero mean, unit variance over all demonstration steps."""
        obs, act = _all_steps(episodes)
        return cls(obs.mean(0), obs.std(0), act.mean(0), act.std(0))

    @classmethod
    def min_max(cls, episodes: Sequence[Trajectory]) -> "FeatureScaler":
        """Maps the demonstrations' range of each feature to [0, 1] (Tran-AD's normalisation)."""
        obs, act = _all_steps(episodes)
        obs_min, act_min = obs.min(0).values, act.min(0).values
        return cls(obs_min, obs.max(0).values - obs_min, act_min, act.max(0).values - act_min)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (obs - self.obs_offset) / self.obs_scale, (act - self.act_offset) / self.act_scale


def _all_steps(episodes: Sequence[Trajectory]) -> tuple[torch.Tensor, torch.Tensor]:
    def stack(arrays):
        return torch.as_tensor(np.concatenate([a[:MAX_EPISODE_STEPS] for a in arrays]),
                               dtype=torch.float32)
    return stack([e.obs for e in episodes]), stack([e.act for e in episodes])


def masked_signals(obs_n: torch.Tensor, act_n: torch.Tensor, lengths: torch.Tensor,
                   horizon: int, even_channels: bool) -> torch.Tensor:
    """Scaled obs [B,T,Do] and act [B,T,Da] -> channels-first signals [B, C, horizon].

    C = Do + Da + 1 mask channel (+1 zero channel when `even_channels`, for the flows' coupling
    split). Positions t >= lengths[b] and t >= T are zero in every channel, including the mask.
    """
    steps = obs_n.shape[1]
    observed = torch.arange(steps, device=obs_n.device)[None, :] < lengths[:, None]
    x = signal_channels(obs_n, act_n, observed, even_channels).transpose(1, 2)
    return nn.functional.pad(x, (0, horizon - steps))


def signal_channels(obs_n: torch.Tensor, act_n: torch.Tensor, observed: torch.Tensor,
                    even_channels: bool) -> torch.Tensor:
    """Scaled obs [B,T,Do], act [B,T,Da] and which of their rows are real steps [B,T] ->
    signals [B, T, C], every channel (the mask included) zero at the other rows."""
    observed = observed[:, :, None]
    zero = torch.zeros((), dtype=obs_n.dtype, device=obs_n.device)
    # `where`, not a product: padding may hold anything, even nan, and must leave no trace
    parts = [torch.where(observed, obs_n, zero), torch.where(observed, act_n, zero),
             observed.to(obs_n.dtype)]
    if even_channels and (obs_n.shape[2] + act_n.shape[2] + 1) % 2 == 1:
        parts.append(torch.zeros_like(parts[2]))
    return torch.cat(parts, dim=2)


def episode_signals(episodes: Sequence[Trajectory], scaler: FeatureScaler, horizon: int,
                    even_channels: bool) -> torch.Tensor:
    """Masked, scaled signals [E, C, horizon] of whole episodes (the sequence models' input)."""
    obs, act, lengths = pad_episodes(episodes, horizon)
    with torch.no_grad():
        obs_n, act_n = scaler(obs, act)
        return masked_signals(obs_n, act_n, lengths, horizon, even_channels)


def keep_prefix(signals: torch.Tensor, prefix_lengths: torch.Tensor) -> torch.Tensor:
    """Zeros every position >= prefix_lengths[n] of signals [N, C, H] (mask channel included)."""
    horizon = signals.shape[2]
    kept = torch.arange(horizon, device=signals.device)[None, :] < prefix_lengths[:, None]
    return signals * kept[:, None, :].to(signals.dtype)


def all_prefix_lengths(lengths: torch.Tensor, steps: int) -> torch.Tensor:
    """[B, T] prefix length min(t + 1, lengths[b]): prefixes past an episode's end repeat its last.

    Clamping keeps the ignored outputs (t >= lengths[b]) finite and free of padding.
    """
    t = torch.arange(1, steps + 1, device=lengths.device)[None, :]
    return torch.minimum(t, lengths[:, None])


class MaskedSequenceScorer(nn.Module):
    """The module contract for a model that scores whole (masked) 200-step sequences.

    `core` maps masked signals [N, C, horizon] to one raw score per sequence [N]. `forward` scores
    every prefix by building its masked copy (batched, `chunk` copies at a time), so a non-causal
    model never sees the future; `score_last` builds only the one copy it needs.
    """

    def __init__(self, scaler: FeatureScaler, core: nn.Module, horizon: int, even_channels: bool,
                 chunk: int = 64):
        super().__init__()
        self.scaler = scaler
        self.core = core
        self.horizon = horizon
        self.even_channels = even_channels
        self.chunk = chunk

    def signals(self, obs: torch.Tensor, act: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        obs_n, act_n = self.scaler(obs, act)
        return masked_signals(obs_n, act_n, lengths, self.horizon, self.even_channels)

    def forward(self, obs: torch.Tensor, act: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        batch, steps = obs.shape[0], obs.shape[1]
        signals = self.signals(obs, act, lengths)
        prefix = all_prefix_lengths(lengths, steps).reshape(-1)
        owner = torch.arange(batch, device=obs.device).repeat_interleave(steps)
        scores: list[torch.Tensor] = []
        for start in range(0, batch * steps, self.chunk):
            end = min(start + self.chunk, batch * steps)
            scores.append(self.core(keep_prefix(signals[owner[start:end]], prefix[start:end])))
        return torch.cat(scores).reshape(batch, steps)

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        return self.core(self.signals(obs, act, lengths))


def gaussian_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-element Gaussian negative log-likelihood without the constant."""
    return 0.5 * (log_var + (target - mean) ** 2 * torch.exp(-log_var))


def member_std(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Unbiased std across the ensemble members along `dim`: the disagreement scores. torch's CPU std
    is slow per element whatever the layout, and for a whole episode it was most of an MLP
    ensemble's forward; the elementwise passes below are an order of magnitude faster there. For
    one step its single call is cheaper, so below a thousand elements it stays (BENCHMARKS.md
    has the measurements)."""
    if x.numel() < 1000:
        return x.std(dim=dim)
    deviation = x - x.mean(dim=dim, keepdim=True)
    return (deviation.pow(2).sum(dim=dim) / (x.shape[dim] - 1)).sqrt()


def soft_bound(log_var: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """Smoothly clamps the predicted log-variance into [low, high] (PETS/MBPO style)."""
    log_var = high - nn.functional.softplus(high - log_var)
    return low + nn.functional.softplus(log_var - low)


class BestOnValidation:
    """Keeps the weights of the epoch with the lowest validation loss (demonstrations only)."""

    def __init__(self, model: nn.Module):
        self.model = model
        self.best_loss = float("inf")
        self.best_epoch = -1
        self.best_state = copy.deepcopy(model.state_dict())

    def update(self, epoch: int, val_loss: float) -> None:
        if val_loss < self.best_loss:
            self.best_loss, self.best_epoch = val_loss, epoch
            self.best_state = copy.deepcopy(self.model.state_dict())

    def restore(self) -> None:
        self.model.load_state_dict(self.best_state)


def member_batches(n: int, members: int, batch_size: int, generator: torch.Generator):
    """One epoch of minibatch rows [members, <= batch_size] over n samples for a batched ensemble:
    each member walks the data in its own random order."""
    order = torch.stack([torch.randperm(n, generator=generator) for _ in range(members)])
    for start in range(0, n, batch_size):
        yield order[:, start:start + batch_size]


def adamw(parameters, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW, so the weight decay is really applied (the original declared it and never did);
    the fused kernel costs a third less per step than the default on a small CPU model."""
    return torch.optim.AdamW(parameters, lr=lr, weight_decay=weight_decay, fused=True)


def scaled_epochs(epochs: int, epochs_scale: float) -> int:
    return max(1, int(round(epochs * epochs_scale)))

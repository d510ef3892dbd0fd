"""Tran-AD (Tuli et al. 2022; reference §5) with a window of 20 steps.

Features F = obs ⊕ act, min-max scaled to [0, 1] by the demonstrations' range. A window of 20
rows (first row repeated for windows that start before step 0) is encoded together with a focus
score (zeros in phase 1, the phase-1 squared error in phase 2) by one transformer encoder
(d_model 2F, F heads, feed-forward 16, dropout 0.1); two decoders reconstruct the window's last
row through Linear + Sigmoid. Loss (1/n) MSE(phase 1) + (1 - 1/n) MSE(phase 2) at epoch n.
Raw score of step t = phase-2 MSE of the window ending at t, averaged over features; the server's
running max makes the prefix score the max over windows ending <= t. Layers are TranAD's
(residual, no LayerNorm) with a real LeakyReLU (the public code's LeakyReLU(True) has slope 1).
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import (BestOnValidation, FeatureScaler, Trajectory, adamw,
                                         pad_episodes, scaled_epochs, seed_everything)


@dataclasses.dataclass
class TranADConfig(DetectorConfig):
    epochs: int = 5  # TranAD's default
    window: int = 20
    feed_forward: int = 16
    dropout: float = 0.1
    lr: float = 1e-3  # TranAD sets lr per dataset (1e-4 .. 9e-3)
    weight_decay: float = 1e-5  # TranAD's AdamW
    lr_step: int = 5
    lr_gamma: float = 0.9
    batch_size: int = 128


class PositionalEncoding(nn.Module):
    """TranAD's encoding: sin + cos of the same frequencies, summed, then dropout."""

    def __init__(self, d_model: int, dropout: float, max_len: int):
        super().__init__()
        position = torch.arange(max_len).float()[:, None]
        frequency = torch.exp(torch.arange(d_model).float() * (-math.log(10000.0) / d_model))
        self.register_buffer("encoding", (torch.sin(position * frequency)
                                          + torch.cos(position * frequency))[:, None, :])
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(x + self.encoding[:x.shape[0]])


class EncoderLayer(nn.Module):
    def __init__(self, d_model: int, heads: int, feed_forward: int, dropout: float):
        super().__init__()
        self.attention = nn.MultiheadAttention(d_model, heads, dropout=dropout)
        self.feed_forward = nn.Sequential(nn.Linear(d_model, feed_forward), nn.LeakyReLU(),
                                          nn.Dropout(dropout), nn.Linear(feed_forward, d_model))
        self.dropout1, self.dropout2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.dropout1(self.attention(x, x, x, need_weights=False)[0])
        return x + self.dropout2(self.feed_forward(x))


class DecoderLayer(nn.Module):
    def __init__(self, d_model: int, heads: int, feed_forward: int, dropout: float):
        super().__init__()
        self.self_attention = nn.MultiheadAttention(d_model, heads, dropout=dropout)
        self.cross_attention = nn.MultiheadAttention(d_model, heads, dropout=dropout)
        self.feed_forward = nn.Sequential(nn.Linear(d_model, feed_forward), nn.LeakyReLU(),
                                          nn.Dropout(dropout), nn.Linear(feed_forward, d_model))
        self.dropout1, self.dropout2, self.dropout3 = (nn.Dropout(dropout), nn.Dropout(dropout),
                                                       nn.Dropout(dropout))

    def forward(self, target: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        target = target + self.dropout1(self.self_attention(target, target, target,
                                                            need_weights=False)[0])
        target = target + self.dropout2(self.cross_attention(target, memory, memory,
                                                             need_weights=False)[0])
        return target + self.dropout3(self.feed_forward(target))


class TranAD(nn.Module):
    def __init__(self, features: int, cfg: TranADConfig):
        super().__init__()
        d_model = 2 * features
        self.features = features
        self.positional = PositionalEncoding(d_model, cfg.dropout, cfg.window)
        self.encoder = EncoderLayer(d_model, features, cfg.feed_forward, cfg.dropout)
        self.decoder1 = DecoderLayer(d_model, features, cfg.feed_forward, cfg.dropout)
        self.decoder2 = DecoderLayer(d_model, features, cfg.feed_forward, cfg.dropout)
        self.output = nn.Sequential(nn.Linear(d_model, features), nn.Sigmoid())

    def encode(self, window: torch.Tensor, focus: torch.Tensor) -> torch.Tensor:
        return self.encoder(self.positional(torch.cat([window, focus], dim=2)
                                            * math.sqrt(self.features)))

    def forward(self, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """window [W, N, F] -> phase-1 and phase-2 reconstructions of its last row [1, N, F]."""
        target = window[-1:].repeat(1, 1, 2)
        phase1 = self.output(self.decoder1(target, self.encode(window, torch.zeros_like(window))))
        phase2 = self.output(self.decoder2(target, self.encode(window, (phase1 - window) ** 2)))
        return phase1, phase2


def windows_ending_at(x: torch.Tensor, ends: torch.Tensor, window: int) -> torch.Tensor:
    """x [B, T, F], ends [B, K] -> windows [W, B*K, F] of rows end-W+1..end; rows before 0 repeat
    row 0 (TranAD's convention for the first steps)."""
    rows = (ends[:, :, None] - window + 1 + torch.arange(window, device=x.device)).clamp_min(0)
    batch, count = ends.shape[0], ends.shape[1]
    picked = x[torch.arange(batch, device=x.device)[:, None, None], rows]  # [B, K, W, F]
    return picked.reshape(batch * count, window, x.shape[2]).transpose(0, 1)


class TranADScorer(nn.Module):
    """Contract module: raw score of step t is the window ending at t, so it is causal as is."""

    def __init__(self, scaler: FeatureScaler, model: TranAD, window: int):
        super().__init__()
        self.scaler = scaler
        self.model = model
        self.window = window

    def window_scores(self, obs: torch.Tensor, act: torch.Tensor,
                      ends: torch.Tensor) -> torch.Tensor:
        obs_n, act_n = self.scaler(obs, act)
        windows = windows_ending_at(torch.cat([obs_n, act_n], dim=2), ends, self.window)
        _, phase2 = self.model(windows)
        return ((phase2[0] - windows[-1]) ** 2).mean(dim=1).reshape(ends.shape[0], ends.shape[1])

    def forward(self, obs: torch.Tensor, act: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        ends = torch.arange(obs.shape[1], device=obs.device)[None, :].expand(obs.shape[0], -1)
        return self.window_scores(obs, act, ends)

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        return self.window_scores(obs, act, (lengths - 1)[:, None])[:, 0]

    @torch.jit.export
    def receptive_field(self) -> int:
        """score_last needs only the window ending at the last step (docs/bundle-format.md)."""
        return self.window


def all_windows(episodes: list[Trajectory], scaler: FeatureScaler,
                cfg: TranADConfig) -> torch.Tensor:
    """Every window ending at a step of an episode, [W, N, F] (scaled)."""
    obs, act, lengths = pad_episodes(episodes, cfg.horizon)
    with torch.no_grad():
        obs_n, act_n = scaler(obs, act)
        x = torch.cat([obs_n, act_n], dim=2)
    return torch.cat([windows_ending_at(x[i:i + 1], torch.arange(int(n))[None, :], cfg.window)
                      for i, n in enumerate(lengths)], dim=1)


def phase2_error(model: TranAD, windows: torch.Tensor, chunk: int = 1024) -> float:
    """Mean phase-2 squared error of the windows' last rows."""
    total = 0.0
    for start in range(0, windows.shape[1], chunk):
        window = windows[:, start:start + chunk]
        total += ((model(window)[1] - window[-1:]) ** 2).mean(dim=(0, 2)).sum().item()
    return total / windows.shape[1]


class TranADDetector(Detector):
    kind = "tranad"
    aggregation = "running_max"
    config_class = TranADConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> nn.Module:
        cfg: TranADConfig = self.config
        generator = seed_everything(seed)
        scaler = FeatureScaler.min_max(train)
        windows, val_windows = all_windows(train, scaler, cfg), all_windows(val, scaler, cfg)
        model = TranAD(windows.shape[2], cfg)
        optimizer = adamw(model.parameters(), cfg.lr, cfg.weight_decay)
        schedule = torch.optim.lr_scheduler.StepLR(optimizer, cfg.lr_step, cfg.lr_gamma)
        best = BestOnValidation(model)
        for epoch in range(scaled_epochs(cfg.epochs, cfg.epochs_scale)):
            n = epoch + 1  # TranAD shifts the loss from phase 1 to phase 2 as epochs pass
            model.train()
            order = torch.randperm(windows.shape[1], generator=generator)
            for start in range(0, len(order), cfg.batch_size):
                window = windows[:, order[start:start + cfg.batch_size]]
                phase1, phase2 = model(window)
                last = window[-1:]
                loss = ((1 / n) * ((phase1 - last) ** 2).mean()
                        + (1 - 1 / n) * ((phase2 - last) ** 2).mean())
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            schedule.step()
            model.eval()
            with torch.no_grad():  # selection by the anomaly score itself: phase-2 error
                best.update(epoch, phase2_error(model, val_windows))
        best.restore()
        self.training_info.update(best_epoch=best.best_epoch, best_val_loss=best.best_loss)
        return TranADScorer(scaler, model.eval(), cfg.window)

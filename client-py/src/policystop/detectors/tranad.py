"""Tran-AD (Tuli et al. 2022) with a window of 20 steps.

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


SCORES_PER_CHUNK = 1 << 19  # attention scores held at once (2 MiB), whatever the batch


class HeadAttention(nn.MultiheadAttention):
    """nn.MultiheadAttention (same parameters, initialisation and training path) with its own
    inference. TranAD's heads are 2 wide (d_model 2F, F heads), and torch's CPU attention
    kernels are built for wide heads: scaled_dot_product_attention was three quarters of a
    200-window forward. Here a head's two components are broadcast products and the softmax runs
    over the outermost dimension, with the (window, head) pairs innermost and contiguous. This halves
    the attention of a 200-window forward (BENCHMARKS.md); for one window (StopCheck) the two
    are within noise. The pairs are taken in chunks only to bound
    the memory of a large batch: chunk size did not change the speed. Keys and values are both
    `memory`, as in every TranAD attention."""

    def __init__(self, embed_dim: int, num_heads: int, dropout: float):
        super().__init__(embed_dim, num_heads, dropout=dropout)
        self.scores_per_chunk = SCORES_PER_CHUNK

    def forward(self, query: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        if self.training:
            return nn.functional.multi_head_attention_forward(
                query, memory, memory, self.embed_dim, self.num_heads, self.in_proj_weight,
                self.in_proj_bias, self.bias_k, self.bias_v, self.add_zero_attn, self.dropout,
                self.out_proj.weight, self.out_proj.bias, training=True, need_weights=False)[0]
        bias = self.in_proj_bias
        assert bias is not None  # nn.MultiheadAttention's default, bias=True
        embed, heads = self.embed_dim, self.num_heads
        width = embed // heads
        q = nn.functional.linear(query, self.in_proj_weight[:embed], bias[:embed])
        kv = nn.functional.linear(memory, self.in_proj_weight[embed:], bias[embed:])
        q = head_components(q * (1.0 / math.sqrt(width)), heads)  # [width, L, N*H]
        k, v = head_components(kv[..., :embed], heads), head_components(kv[..., embed:], heads)
        pairs = q.shape[2]
        chunk = max(1, self.scores_per_chunk // (q.shape[1] * k.shape[1]))
        if pairs <= chunk:
            out = self.attend(q, k, v)
        else:
            out = torch.cat([self.attend(q[:, :, start:start + chunk], k[:, :, start:start + chunk],
                                         v[:, :, start:start + chunk])
                             for start in range(0, pairs, chunk)], dim=2)
        out = out.permute(1, 2, 0).reshape(query.shape[0], query.shape[1], embed)
        return self.out_proj(out)

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """softmax(q k^T) v of head components q [width, L, P], k and v [width, S, P]."""
        if k.shape[1] == 1:  # a softmax over one key is exactly 1 (the decoders' self-attention)
            return v.expand(-1, q.shape[1], -1)
        keys, queries = k.unsqueeze(2), q.unsqueeze(1)
        scores = keys[0] * queries[0]  # [S, L, P]
        for c in range(1, q.shape[0]):
            scores.addcmul_(keys[c], queries[c])
        # exp of an argument below about -87 leaves torch's vectorised path (100x slower);
        # a key 30 below the best has weight < 1e-13 either way, under float32's resolution
        scores.sub_(scores.amax(dim=0)).clamp_(min=-30.0).exp_()
        scores.div_(scores.sum(dim=0))
        return (scores.unsqueeze(0) * v.unsqueeze(2)).sum(dim=1)


def head_components(x: torch.Tensor, heads: int) -> torch.Tensor:
    """[L, N, E] -> [E/H, L, N*H]: each of a head's E/H components, (sequence, head) innermost."""
    steps, batch, embed = x.shape[0], x.shape[1], x.shape[2]
    return x.reshape(steps, batch * heads, embed // heads).permute(2, 0, 1).contiguous()


class EncoderLayer(nn.Module):
    def __init__(self, d_model: int, heads: int, feed_forward: int, dropout: float):
        super().__init__()
        self.attention = HeadAttention(d_model, heads, dropout=dropout)
        self.feed_forward = nn.Sequential(nn.Linear(d_model, feed_forward), nn.LeakyReLU(),
                                          nn.Dropout(dropout), nn.Linear(feed_forward, d_model))
        self.dropout1, self.dropout2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.dropout1(self.attention(x, x))
        return x + self.dropout2(self.feed_forward(x))


class DecoderLayer(nn.Module):
    def __init__(self, d_model: int, heads: int, feed_forward: int, dropout: float):
        super().__init__()
        self.self_attention = HeadAttention(d_model, heads, dropout=dropout)
        self.cross_attention = HeadAttention(d_model, heads, dropout=dropout)
        self.feed_forward = nn.Sequential(nn.Linear(d_model, feed_forward), nn.LeakyReLU(),
                                          nn.Dropout(dropout), nn.Linear(feed_forward, d_model))
        self.dropout1, self.dropout2, self.dropout3 = (nn.Dropout(dropout), nn.Dropout(dropout),
                                                       nn.Dropout(dropout))

    def forward(self, target: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        target = target + self.dropout1(self.self_attention(target, target))
        target = target + self.dropout2(self.cross_attention(target, memory))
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

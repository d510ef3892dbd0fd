"""Sub-trajectory ensemble state predictor (reference §5; the paper's "Sub-trajectory SP").

Each of five CNN members reads a prefix s_0..s_{k-1}, a_0..a_{k-1} in a fixed 200-step buffer
(scaled, masked beyond k, mask channel) and predicts a Gaussian over the scaled s_k:
Conv1d(D, D, 3) -> LayerNorm -> GELU -> Conv1d(D, 15, 3) -> GELU -> Dropout(0.5) ->
Linear(15*200, 2*obs). Trained on every prefix of every demonstration with the Gaussian NLL.
Raw score of prefix 0..t = std across members of the predicted next-state mean (from the whole
prefix), averaged over dims; the server aggregates with a running max. The five members run as
one grouped convolution; each draws its own minibatches.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import (BestOnValidation, FeatureScaler, MaskedSequenceScorer,
                                         Trajectory, adamw, episode_signals, gaussian_nll,
                                         keep_prefix, scaled_epochs, seed_everything, soft_bound)
from policystop.detectors.mlp_ensemble import EnsembleLinear


@dataclasses.dataclass
class CNNEnsembleConfig(DetectorConfig):
    # not stated by the study. An epoch visits every prefix of every demo (~27k at 250 demos,
    # 1.5-2.5 min on one shared CPU thread); at 250 demos validation NLL was best after epoch 1
    # of 8, so 4 keep the six detectors inside the 60-minute budget with a margin
    epochs: int = 4
    members: int = 5
    conv_channels: int = 15
    dropout: float = 0.5
    log_var_bounds: tuple[float, float] = (-5.0, 0.5)
    lr: float = 8e-4
    weight_decay: float = 1e-4
    batch_size: int = 64


class CNNEnsemble(nn.Module):
    def __init__(self, members: int, channels: int, state_dim: int, horizon: int,
                 conv_channels: int, dropout: float, log_var_bounds: tuple[float, float]):
        super().__init__()
        self.members, self.channels, self.state_dim = members, channels, state_dim
        self.conv1 = nn.Conv1d(members * channels, members * channels, 3, padding=1, groups=members)
        # LayerNorm over each member's channels at every position, with per-member affine
        self.norm_weight = nn.Parameter(torch.ones(members, channels, 1))
        self.norm_bias = nn.Parameter(torch.zeros(members, channels, 1))
        self.conv2 = nn.Conv1d(members * channels, members * conv_channels, 3, padding=1,
                               groups=members)
        self.dropout = nn.Dropout(dropout)
        self.head = EnsembleLinear(members, conv_channels * horizon, 2 * state_dim)
        self.log_var_low, self.log_var_high = log_var_bounds

    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [N, M, C, H] (each member its own sequence) -> mean, log_var [M, N, state_dim]."""
        n, horizon = x.shape[0], x.shape[3]
        h = self.conv1(x.reshape(n, self.members * self.channels, horizon))
        h = h.reshape(n, self.members, self.channels, horizon)
        h = nn.functional.layer_norm(h.transpose(2, 3), [self.channels]).transpose(2, 3)
        h = nn.functional.gelu(h * self.norm_weight + self.norm_bias)
        h = self.dropout(nn.functional.gelu(self.conv2(h.reshape(n, -1, horizon))))
        out = self.head(h.reshape(n, self.members, -1).transpose(0, 1))
        mean, log_var = out[..., :self.state_dim], out[..., self.state_dim:]
        return mean, soft_bound(log_var, self.log_var_low, self.log_var_high)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Masked prefixes [N, C, H] -> member disagreement on the next state [N]."""
        mean, _ = self.predict(x.unsqueeze(1).expand(-1, self.members, -1, -1))
        return mean.std(dim=0).mean(dim=1)


def every_prefix(lengths: torch.Tensor) -> torch.Tensor:
    """All (episode, k) with 1 <= k < length: prefix 0..k-1 predicts s_k. Returns [P, 2]."""
    return torch.cat([torch.stack([torch.full((int(n) - 1,), e), torch.arange(1, int(n))], 1)
                      for e, n in enumerate(lengths)])


class CNNEnsembleDetector(Detector):
    kind = "cnn_ensemble"
    aggregation = "running_max"
    config_class = CNNEnsembleConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> nn.Module:
        cfg: CNNEnsembleConfig = self.config
        generator = seed_everything(seed)
        scaler = FeatureScaler.standard(train)

        state_dim = train[0].obs.shape[1]

        def prepare(episodes: list[Trajectory]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            signals = episode_signals(episodes, scaler, cfg.horizon, even_channels=False)
            lengths = signals[:, -1].sum(dim=1).long()  # the mask channel counts observed steps
            states = signals[:, :state_dim].transpose(1, 2)  # scaled s_t as [E, H, Do]
            return signals, states, every_prefix(lengths)

        train_signals, train_states, train_pairs = prepare(train)
        val_signals, val_states, val_pairs = prepare(val)
        model = CNNEnsemble(cfg.members, train_signals.shape[1], state_dim, cfg.horizon,
                            cfg.conv_channels, cfg.dropout, cfg.log_var_bounds)
        optimizer = adamw(model.parameters(), cfg.lr, cfg.weight_decay)
        best = BestOnValidation(model)

        def batch(signals, states, pairs):  # pairs [M, N, 2] -> x [N, M, C, H], target [M, N, Do]
            episode, k = pairs[..., 0], pairs[..., 1]
            x = keep_prefix(signals[episode.reshape(-1)], k.reshape(-1))
            x = x.reshape(*episode.shape, *x.shape[1:]).transpose(0, 1)
            return x, states[episode, k]

        n = len(train_pairs)
        for epoch in range(scaled_epochs(cfg.epochs, cfg.epochs_scale)):
            model.train()
            order = torch.stack([torch.randperm(n, generator=generator)
                                 for _ in range(cfg.members)])
            for start in range(0, n, cfg.batch_size):
                pairs = train_pairs[order[:, start:start + cfg.batch_size]]
                x, target = batch(train_signals, train_states, pairs)
                mean, log_var = model.predict(x)
                loss = gaussian_nll(mean, log_var, target).mean()
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            model.eval()
            with torch.no_grad():
                total = 0.0
                for start in range(0, len(val_pairs), 512):
                    pairs = val_pairs[start:start + 512].unsqueeze(0).expand(cfg.members, -1, -1)
                    x, target = batch(val_signals, val_states, pairs)
                    mean, log_var = model.predict(x)
                    total += gaussian_nll(mean, log_var, target).mean(dim=(0, 2)).sum().item()
                best.update(epoch, total / len(val_pairs))
        best.restore()
        self.training_info.update(best_epoch=best.best_epoch, best_val_loss=best.best_loss)
        return MaskedSequenceScorer(scaler, model.eval(), cfg.horizon, even_channels=False)

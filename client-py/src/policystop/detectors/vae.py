"""Convolutional VAE over 200-step sequences (the paper's VAE baseline).

Residual Conv1d encoder 128 -> 64 -> 32 channels with two stride-2 downsamples (200 -> 50), a
32-d latent, mirrored decoder; loss = masked MSE + 1.0 * KL. Input: scaled obs ⊕ act ⊕ mask
channel, masked beyond the prefix. Trained on one random prefix K ~ U{1..200} per demonstration
per epoch, because it is asked to score prefixes. Score of prefix 0..t = reconstruction MSE over
the observed steps and features, decoding the mean latent (the study's sampled latent made
scores noisy).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import (BestOnValidation, FeatureScaler, MaskedSequenceScorer,
                                         Trajectory, adamw, episode_signals, keep_prefix,
                                         scaled_epochs, seed_everything)


@dataclasses.dataclass
class VAEConfig(DetectorConfig):
    # not stated by the study; an epoch = one random prefix per demonstration. At 250 demos the
    # validation loss was best at epoch 92 of 300, so 150 halve the time (~8 min) at no loss
    epochs: int = 150
    channels: tuple[int, int, int] = (128, 64, 32)
    latent: int = 32
    kl_weight: float = 1.0
    lr: float = 3e-4
    weight_decay: float = 1e-4
    batch_size: int = 64
    val_draws: int = 4
    chunk: int = 64


class ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.net = nn.Sequential(nn.GELU(), nn.Conv1d(channels, channels, 3, padding=1),
                                 nn.GELU(), nn.Conv1d(channels, channels, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class ConvVAE(nn.Module):
    def __init__(self, in_channels: int, horizon: int, cfg: VAEConfig):
        super().__init__()
        if horizon % 4:
            raise ValueError("the VAE downsamples twice by 2: horizon must be a multiple of 4")
        wide, mid, narrow = cfg.channels
        self.features = in_channels - 1  # every channel but the last (the mask) is reconstructed
        self.bottleneck = (narrow, horizon // 4)
        self.encoder = nn.Sequential(
            nn.Conv1d(in_channels, wide, 5, padding=2), ResidualBlock(wide),
            nn.Conv1d(wide, mid, 4, stride=2, padding=1), ResidualBlock(mid),
            nn.Conv1d(mid, narrow, 4, stride=2, padding=1), ResidualBlock(narrow),
            nn.Flatten(), nn.Linear(narrow * horizon // 4, 2 * cfg.latent))
        self.decoder_input = nn.Linear(cfg.latent, narrow * horizon // 4)
        self.decoder = nn.Sequential(
            ResidualBlock(narrow), nn.ConvTranspose1d(narrow, mid, 4, stride=2, padding=1),
            ResidualBlock(mid), nn.ConvTranspose1d(mid, wide, 4, stride=2, padding=1),
            ResidualBlock(wide), nn.Conv1d(wide, self.features, 5, padding=2))
        self.latent_dim = cfg.latent

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.encoder(x)
        return out[:, :self.latent_dim], out[:, self.latent_dim:]

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        channels, steps = self.bottleneck
        return self.decoder(self.decoder_input(z).reshape(-1, channels, steps))

    def masked_mse(self, x: torch.Tensor, reconstruction: torch.Tensor) -> torch.Tensor:
        """Mean squared error over observed steps (mask channel = 1) and features [N]."""
        observed = x[:, -1:]
        error = ((reconstruction - x[:, :self.features]) ** 2 * observed).sum(dim=(1, 2))
        return error / (observed.sum(dim=(1, 2)) * self.features).clamp_min(1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Deterministic score: reconstruction error decoding the mean latent [N]."""
        mean, _ = self.encode(x)
        return self.masked_mse(x, self.decode(mean))

    def loss_per_sequence(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        mean, log_var = self.encode(x)
        z = mean + torch.exp(0.5 * log_var) * torch.randn(mean.shape, generator=generator)
        kl = -0.5 * (1 + log_var - mean ** 2 - log_var.exp()).mean(dim=1)
        return self.masked_mse(x, self.decode(z)) + kl


class VAEDetector(Detector):
    kind = "vae"
    aggregation = "instantaneous"
    config_class = VAEConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> nn.Module:
        cfg: VAEConfig = self.config
        generator = seed_everything(seed)
        scaler = FeatureScaler.standard(train)
        signals = episode_signals(train, scaler, cfg.horizon, even_channels=False)
        val_signals = episode_signals(val, scaler, cfg.horizon, even_channels=False)
        val_k = torch.randint(1, cfg.horizon + 1, (len(val) * cfg.val_draws,),
                              generator=torch.Generator().manual_seed(seed + 1))
        val_inputs = keep_prefix(val_signals.repeat(cfg.val_draws, 1, 1), val_k)
        val_generator_seed = seed + 2

        model = ConvVAE(signals.shape[1], cfg.horizon, cfg)
        optimizer = adamw(model.parameters(), cfg.lr, cfg.weight_decay)
        best = BestOnValidation(model)
        for epoch in range(scaled_epochs(cfg.epochs, cfg.epochs_scale)):
            model.train()
            order = torch.randperm(len(signals), generator=generator)
            for start in range(0, len(signals), cfg.batch_size):
                rows = order[start:start + cfg.batch_size]
                k = torch.randint(1, cfg.horizon + 1, (len(rows),), generator=generator)
                loss = model.loss_per_sequence(keep_prefix(signals[rows], k), generator).mean()
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            model.eval()
            with torch.no_grad():
                val_generator = torch.Generator().manual_seed(val_generator_seed)
                best.update(epoch, model.loss_per_sequence(val_inputs, val_generator).mean().item())
        best.restore()
        self.training_info.update(best_epoch=best.best_epoch, best_val_loss=best.best_loss)
        return MaskedSequenceScorer(scaler, model.eval(), cfg.horizon, even_channels=False,
                                    chunk=cfg.chunk)

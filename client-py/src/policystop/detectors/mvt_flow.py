"""MVT-Flow (voraus-AD): a normalising flow over whole 200-step sequences.

Input (B, S, 200): scaled obs ⊕ act ⊕ mask channel (+ a zero channel to make S even), masked
beyond the episode's end. Four blocks of [fixed random channel permutation + GLOW affine coupling];
each coupling subnet is Conv1d(S/2 -> 2S, k=13, dilation 2, same/replicate padding) -> ReLU ->
Conv1d(2S -> S, k=1), scales clamped as s = 1.2 * 0.636 * atan(raw).
Train loss mean((sum z^2 - log det) / (S*T)); score 0.5 * sum z^2 - log det. The flow is not
causal (each output sees about ±96 steps), so prefix t is scored on its own masked copy; the
plain flow is trained on full episodes only, the paper's baseline for the weighted-masked variant.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import (BestOnValidation, FeatureScaler, MaskedSequenceScorer,
                                         Trajectory, adamw, episode_signals, scaled_epochs,
                                         seed_everything)

ATAN_TO_UNIT = 0.636  # ~2/pi: 0.636 * atan(.) lies in (-1, 1)
MATMUL_MAX_SEQUENCES = 16  # see CouplingSubnet.forward


@dataclasses.dataclass
class MVTFlowConfig(DetectorConfig):
    epochs: int = 70
    lr_milestones: tuple[int, ...] = (11, 61)
    lr_gamma: float = 0.1
    lr: float = 8e-4
    weight_decay: float = 1e-4
    batch_size: int = 32
    coupling_blocks: int = 4
    kernel_size: int = 13
    dilation: int = 2
    hidden_factor: int = 2  # subnet width = hidden_factor * S
    clamp: float = 1.2
    chunk: int = 64  # masked prefix copies per batch inside forward (memory bound)


class CouplingSubnet(nn.Module):
    def __init__(self, in_channels: int, hidden: int, out_channels: int, kernel_size: int,
                 dilation: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(in_channels, hidden, kernel_size, dilation=dilation, padding="same",
                      padding_mode="replicate"),
            nn.ReLU(),
            nn.Conv1d(hidden, out_channels, 1))
        self.kernel_size, self.dilation = kernel_size, dilation
        self.matmul_max_sequences = MATMUL_MAX_SEQUENCES

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # StopCheck scores one sequence, or a cross-session batch of at most 16. For one, the
        # CPU convolution falls back to a reference kernel for the dilated conv (oneDNN only
        # from two sequences up), which was most of a scoring pass; up to 16 the matmuls are
        # still faster than oneDNN, and from there (training, ScoreEpisodes' chunks) slower.
        if x.shape[0] <= self.matmul_max_sequences and not self.training:
            return self.as_matmuls(x)
        return self.net(x)

    def as_matmuls(self, x: torch.Tensor) -> torch.Tensor:
        """The same subnet as two matmuls over the positions (im2col)."""
        dilated, pointwise = self.net[0], self.net[2]
        bias1, bias2 = dilated.bias, pointwise.bias
        assert bias1 is not None and bias2 is not None
        batch, steps = x.shape[0], x.shape[2]
        reach = self.dilation * (self.kernel_size - 1) // 2
        padded = nn.functional.pad(x, (reach, reach), mode="replicate")
        taps = padded.unfold(2, 2 * reach + 1, 1)[..., ::self.dilation]  # [B, Cin, T, k]
        cols = taps.permute(0, 2, 1, 3).reshape(batch * steps, -1)
        h = torch.relu(torch.addmm(bias1, cols, dilated.weight.flatten(1).t()))
        out = torch.addmm(bias2, h, pointwise.weight.flatten(1).t())
        return out.reshape(batch, steps, -1).transpose(1, 2)


class GlowCoupling(nn.Module):
    """Fixed random channel permutation, then GLOW's two affine half-couplings."""

    def __init__(self, channels: int, hidden: int, kernel_size: int, dilation: int, clamp: float,
                 permutation: torch.Tensor):
        super().__init__()
        self.half = channels // 2
        self.register_buffer("permutation", permutation)
        self.subnet1 = CouplingSubnet(self.half, hidden, 2 * self.half, kernel_size, dilation)
        self.subnet2 = CouplingSubnet(self.half, hidden, 2 * self.half, kernel_size, dilation)
        self.scale_limit = clamp * ATAN_TO_UNIT  # |log scale| < clamp

    def affine(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Subnet output -> clamped log-scale and shift of the other half."""
        log_scale = self.scale_limit * torch.atan(raw[:, :self.half])
        return log_scale, raw[:, self.half:]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = x[:, self.permutation]
        x1, x2 = x[:, :self.half], x[:, self.half:]
        s2, t2 = self.affine(self.subnet2(x2))
        y1 = x1 * torch.exp(s2) + t2
        s1, t1 = self.affine(self.subnet1(y1))
        y2 = x2 * torch.exp(s1) + t1
        return torch.cat([y1, y2], dim=1), s1.sum(dim=(1, 2)) + s2.sum(dim=(1, 2))


class MVTFlow(nn.Module):
    def __init__(self, channels: int, cfg: MVTFlowConfig, seed: int):
        super().__init__()
        if channels % 2:
            raise ValueError("MVT-Flow needs an even number of signals")
        generator = torch.Generator().manual_seed(seed)
        self.blocks = nn.ModuleList(
            GlowCoupling(channels, cfg.hidden_factor * channels, cfg.kernel_size, cfg.dilation,
                         cfg.clamp, torch.randperm(channels, generator=generator))
            for _ in range(cfg.coupling_blocks))

    def latent(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [N, S, T] -> z [N, S, T], log det of the Jacobian [N]."""
        log_det = torch.zeros(x.shape[0], device=x.device)
        for block in self.blocks:
            x, block_log_det = block(x)
            log_det = log_det + block_log_det
        return x, log_det

    def loss_per_sequence(self, x: torch.Tensor) -> torch.Tensor:
        """Training objective of each sequence, (sum z^2 - log det) / (S*T) [N]."""
        z, log_det = self.latent(x)
        return (z.pow(2).sum(dim=(1, 2)) - log_det) / (x.shape[1] * x.shape[2])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Anomaly score 0.5 * sum z^2 - log det, the NLL up to a constant [N]."""
        z, log_det = self.latent(x)
        return 0.5 * z.pow(2).sum(dim=(1, 2)) - log_det


def train_flow(signals: torch.Tensor, cfg: MVTFlowConfig, seed: int,
               sample_batch, val_loss) -> tuple[MVTFlow, BestOnValidation]:
    """The training loop both flows share; `sample_batch(signals, rows, generator)` returns
    (inputs, per-sequence loss weights) and `val_loss(flow)` the selection criterion."""
    generator = seed_everything(seed)
    flow = MVTFlow(signals.shape[1], cfg, seed)
    epochs = scaled_epochs(cfg.epochs, cfg.epochs_scale)
    milestones = [scaled_epochs(m, cfg.epochs_scale) for m in cfg.lr_milestones]
    optimizer = adamw(flow.parameters(), cfg.lr, cfg.weight_decay)
    schedule = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones, gamma=cfg.lr_gamma)
    best = BestOnValidation(flow)
    for epoch in range(epochs):
        flow.train()
        order = torch.randperm(len(signals), generator=generator)
        for start in range(0, len(signals), cfg.batch_size):
            x, weight = sample_batch(signals, order[start:start + cfg.batch_size], generator)
            loss = (weight * flow.loss_per_sequence(x)).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        schedule.step()
        flow.eval()
        with torch.no_grad():
            best.update(epoch, val_loss(flow))
    best.restore()
    return flow.eval(), best


class MVTFlowDetector(Detector):
    kind = "mvt_flow"
    aggregation = "instantaneous"
    config_class = MVTFlowConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> nn.Module:
        cfg: MVTFlowConfig = self.config
        scaler = FeatureScaler.standard(train)
        signals = episode_signals(train, scaler, cfg.horizon, even_channels=True)
        val_signals = episode_signals(val, scaler, cfg.horizon, even_channels=True)

        def full_episodes(signals, rows, generator):
            return signals[rows], torch.ones(len(rows))

        flow, best = train_flow(signals, cfg, seed, full_episodes,
                                lambda flow: flow.loss_per_sequence(val_signals).mean().item())
        self.training_info.update(best_epoch=best.best_epoch, best_val_loss=best.best_loss)
        return MaskedSequenceScorer(scaler, flow, cfg.horizon, even_channels=True, chunk=cfg.chunk)

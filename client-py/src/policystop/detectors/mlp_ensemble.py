"""Single-step ensemble state predictor (the paper's "Single SP").

Five MLPs (4 hidden layers of 64, Swish) each predict a Gaussian over the scaled s_{t+1} from the
scaled (s_t, a_t), trained with the Gaussian NLL and a log-variance soft-bounded to [-5, 0.5].
Raw score of step t = std across members of the predicted mean, averaged over state dims; the
server aggregates with a running max (the paper applies the predictor sequentially and keeps the
maximum). The five members run as one batched network; each draws its own minibatches.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import (BestOnValidation, FeatureScaler, Trajectory, adamw,
                                         gaussian_nll, member_batches, member_std, scaled_epochs,
                                         seed_everything, soft_bound)


@dataclasses.dataclass
class MLPEnsembleConfig(DetectorConfig):
    epochs: int = 300
    members: int = 5
    hidden: int = 64
    layers: int = 4
    log_var_bounds: tuple[float, float] = (-5.0, 0.5)
    lr: float = 8e-4
    weight_decay: float = 1e-4
    batch_size: int = 64


class EnsembleLinear(nn.Module):
    """`members` independent linear layers applied to x [M, N, in] in one batched matmul."""

    def __init__(self, members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(
            torch.empty(members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """`members` MLPs with one output in one batched network: inputs [M, N, in] -> [M, N] (the
    force forecast's log force, the progress estimate's increments)."""

    def __init__(self, members: int, in_features: int, hidden: int, layers: int):
        super().__init__()
        sizes = [in_features] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            blocks += [EnsembleLinear(members, a, b), nn.SiLU()]
        blocks.append(EnsembleLinear(members, hidden, 1))
        self.net = nn.Sequential(*blocks)
        self.members = members

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)[..., 0]


class MLPEnsemble(nn.Module):
    def __init__(self, members: int, in_features: int, state_dim: int, hidden: int, layers: int,
                 log_var_bounds: tuple[float, float]):
        super().__init__()
        sizes = [in_features] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            blocks += [EnsembleLinear(members, a, b), nn.SiLU()]  # SiLU = Swish
        self.body = nn.Sequential(*blocks)
        self.head = EnsembleLinear(members, hidden, 2 * state_dim)
        self.members = members
        self.state_dim = state_dim
        self.log_var_low, self.log_var_high = log_var_bounds

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [M, N, in] (each member its own rows) -> mean, log_var [M, N, state_dim]."""
        out = self.head(self.body(x))
        mean, log_var = out[..., :self.state_dim], out[..., self.state_dim:]
        return mean, soft_bound(log_var, self.log_var_low, self.log_var_high)


class MLPEnsembleScorer(nn.Module):
    """Contract module: raw score of step t depends on (s_t, a_t) only, so it is causal as is."""

    def __init__(self, scaler: FeatureScaler, ensemble: MLPEnsemble):
        super().__init__()
        self.scaler = scaler
        self.ensemble = ensemble

    def step_scores(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """obs [N, Do], act [N, Da] -> disagreement [N]."""
        obs_n, act_n = self.scaler(obs, act)
        x = torch.cat([obs_n, act_n], dim=1)
        mean, _ = self.ensemble(x.unsqueeze(0).expand(self.ensemble.members, -1, -1))
        return member_std(mean, 0).mean(dim=1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        batch, steps = obs.shape[0], obs.shape[1]
        return self.step_scores(obs.reshape(batch * steps, -1), act.reshape(batch * steps, -1)
                                ).reshape(batch, steps)

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        rows = torch.arange(obs.shape[0], device=obs.device)
        return self.step_scores(obs[rows, lengths - 1], act[rows, lengths - 1])

    @torch.jit.export
    def receptive_field(self) -> int:
        """score_last needs only the last step (bundle contract extension, docs/bundle-format.md)."""
        return 1


def transitions(episodes: list[Trajectory],
                scaler: FeatureScaler) -> tuple[torch.Tensor, torch.Tensor]:
    """Scaled (s_t, a_t) -> s_{t+1} pairs of every episode."""
    inputs, targets = [], []
    for e in episodes:
        obs_n, act_n = scaler(torch.as_tensor(e.obs, dtype=torch.float32),
                              torch.as_tensor(e.act, dtype=torch.float32))
        inputs.append(torch.cat([obs_n[:-1], act_n[:-1]], dim=1))
        targets.append(obs_n[1:])
    return torch.cat(inputs), torch.cat(targets)


class MLPEnsembleDetector(Detector):
    kind = "mlp_ensemble"
    aggregation = "running_max"
    config_class = MLPEnsembleConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> nn.Module:
        cfg: MLPEnsembleConfig = self.config
        generator = seed_everything(seed)
        scaler = FeatureScaler.standard(train)
        with torch.no_grad():
            x_train, y_train = transitions(train, scaler)
            x_val, y_val = transitions(val, scaler)
        ensemble = MLPEnsemble(cfg.members, x_train.shape[1], y_train.shape[1], cfg.hidden,
                               cfg.layers, cfg.log_var_bounds)
        optimizer = adamw(ensemble.parameters(), cfg.lr, cfg.weight_decay)
        best = BestOnValidation(ensemble)
        n = len(x_train)
        for epoch in range(scaled_epochs(cfg.epochs, cfg.epochs_scale)):
            ensemble.train()
            for rows in member_batches(n, cfg.members, cfg.batch_size, generator):
                mean, log_var = ensemble(x_train[rows])
                loss = gaussian_nll(mean, log_var, y_train[rows]).mean()
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            ensemble.eval()
            with torch.no_grad():
                x = x_val.unsqueeze(0).expand(cfg.members, -1, -1)
                mean, log_var = ensemble(x)
                best.update(epoch, gaussian_nll(mean, log_var, y_val.expand_as(mean)).mean().item())
        best.restore()
        self.training_info.update(best_epoch=best.best_epoch, best_val_loss=best.best_loss)
        return MLPEnsembleScorer(scaler, ensemble)

"""Sub-trajectory ensemble state predictor (the paper's "Sub-trajectory SP").

Each of five CNN members reads a prefix s_0..s_{k-1}, a_0..a_{k-1} in a fixed 200-step buffer
(scaled, masked beyond k, mask channel) and predicts a Gaussian over the scaled s_k:
Conv1d(D, D, 3) -> LayerNorm -> GELU -> Conv1d(D, 15, 3) -> GELU -> Dropout(0.5) ->
Linear(15*200, 2*obs). Trained on every prefix of every demonstration with the Gaussian NLL.
Raw score of prefix 0..t = std across members of the predicted next-state mean (from the whole
prefix), averaged over dims, minus the mean of that disagreement at step t on the validation
demonstrations; the server aggregates with a running max. The five members run as one grouped
convolution; each draws its own minibatches.

Why the per-step baseline (not in the study): with a short prefix the members disagree most, for
every episode alike. On Feeding at paper size the uncentred disagreement was 0.42 at step 0 for
successes and failures alike and fell to 0.19 by step 40, so the running max stayed at its step-0
value for about 100 steps: AUROC 0.50 at 10-50 % and 0.57 at 75 %. The validation
demonstrations' mean at each step removes that common decay and nothing episode-specific.

Scoring is exact but not a masked pass per prefix (`CNNPrefixScorer`): the two k=3 convolutions
give every conv feature a reach of ±2 steps and the head is linear, so for a prefix of length k
the features at p <= k-3 are those of the whole episode, those at p >= k+2 those of an all-masked
input, and only the four in between need the prefix's own window. All prefixes of an episode then
cost one convolution pass plus four positions each, instead of 200 positions each.

The same decomposition streams (`score_step`, docs/bundle-format.md): the whole-episode terms at
p <= k-3 are a running sum, so a StopCheck step carries that sum [M, O] as its state and computes
five positions from the prefix's last five steps: a constant cost per step, where `score_last`
(the definition) is a masked 200-step pass.
"""

from __future__ import annotations

import dataclasses
from typing import Tuple

import torch
from torch import nn

from policystop.detectors.base import Detector, DetectorConfig
from policystop.detectors.common import (BestOnValidation, FeatureScaler, Trajectory, adamw,
                                         episode_signals, gaussian_nll, keep_prefix,
                                         masked_signals, member_std, pad_episodes, scaled_epochs,
                                         seed_everything, signal_channels, soft_bound)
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

    def normalize(self, h: torch.Tensor) -> torch.Tensor:
        """conv1 output [N, M*C, L] -> conv2 input: per-member LayerNorm, affine, GELU."""
        n, steps = h.shape[0], h.shape[2]
        h = h.reshape(n, self.members, self.channels, steps)
        h = nn.functional.layer_norm(h.transpose(2, 3), [self.channels]).transpose(2, 3)
        h = nn.functional.gelu(h * self.norm_weight + self.norm_bias)
        return h.reshape(n, self.members * self.channels, steps)

    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [N, M, C, H] (each member its own sequence) -> mean, log_var [M, N, state_dim]."""
        n, horizon = x.shape[0], x.shape[3]
        h = self.normalize(self.conv1(x.reshape(n, self.members * self.channels, horizon)))
        h = self.dropout(nn.functional.gelu(self.conv2(h)))
        out = self.head(h.reshape(n, self.members, -1).transpose(0, 1))
        mean, log_var = out[..., :self.state_dim], out[..., self.state_dim:]
        return mean, soft_bound(log_var, self.log_var_low, self.log_var_high)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Masked prefixes [N, C, H] -> member disagreement on the next state [N]."""
        mean, _ = self.predict(x.unsqueeze(1).expand(-1, self.members, -1, -1))
        return member_std(mean, 0).mean(dim=1)


class CNNPrefixScorer(nn.Module):
    """The module contract for a trained `CNNEnsemble`. `score_last` is the definition (one masked
    200-step pass); `forward` equals one such pass per prefix but is computed by decomposition
    (module docstring): head output of prefix k = bias + whole-episode terms at p <= k-3 +
    all-masked terms at p >= k+2 + the terms of the four window positions k-2..k+1, computed
    from the prefix's last four steps."""

    def __init__(self, scaler: FeatureScaler, model: CNNEnsemble, horizon: int):
        super().__init__()
        self.scaler = scaler
        self.model = model.eval()
        self.horizon = horizon
        self.members, self.state_dim = model.members, model.state_dim
        self.features = model.conv2.out_channels // model.members
        # the demonstrations' mean raw disagreement at each step (set by `fit_baseline`)
        self.register_buffer("baseline", torch.zeros(horizon))
        with torch.no_grad():  # all-masked tail: suffix sums of its head terms, [H+1, M, O]
            masked = torch.zeros(1, model.channels, horizon)
            terms = self.head_terms(self.conv_features(masked), self.head_weight())[0]
            tail = terms.flip(0).cumsum(0).flip(0)
            self.register_buffer("masked_tail", torch.cat([tail, torch.zeros_like(tail[:1])]))

    def conv_features(self, x: torch.Tensor) -> torch.Tensor:
        """Masked signals [N, C, L] -> conv features [N, M, F, L] (zero-padded 'same' convs)."""
        m = self.model
        h = m.normalize(m.conv1(x.repeat(1, self.members, 1)))
        h = nn.functional.gelu(m.conv2(h))
        return h.reshape(x.shape[0], self.members, self.features, x.shape[2])

    def head_weight(self) -> torch.Tensor:
        """The head's weight as [H, M, F, O] (its flattened input is feature-major)."""
        weight = self.model.head.weight.reshape(self.members, self.features, self.horizon, -1)
        return weight.permute(2, 0, 1, 3).contiguous()

    def head_weight_at(self, positions: torch.Tensor) -> torch.Tensor:
        """The head's weight at positions [N] as [N, M, F, O], without copying the rest."""
        rows = positions[:, None] + self.horizon * torch.arange(self.features, device=positions.device)
        weight = self.model.head.weight.index_select(1, rows.reshape(-1))
        return weight.reshape(self.members, positions.shape[0], self.features, -1).transpose(0, 1)

    def head_terms(self, h: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """Conv features [N, M, F, L] (positions 0..L-1) -> each position's head term [N, L, M, O].
        A broadcast product, not einsum: that would be a thousand tiny matmuls on the CPU."""
        return (h.permute(0, 3, 1, 2)[..., None] * weight[None, :h.shape[3]]).sum(dim=3)

    def window_features(self, last: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Conv features at positions k-L+2..k+1 of prefixes of lengths k [P], from their last L
        steps `last` [P, L, C] (zero rows before step 0) -> [P, L, M, F]. The convolutions run
        unpadded on [last, 0, 0, 0, 0], conv2's input zeroed outside 0..H-1 as its padding would
        be, and as matmuls over position rows: on a few positions the CPU's convolution kernels
        cost several times more in set-up than in arithmetic."""
        m = self.model
        bias1, bias2 = m.conv1.bias, m.conv2.bias
        assert bias1 is not None and bias2 is not None  # both convolutions have one
        prefixes, steps = last.shape[0], last.shape[1]
        cols = nn.functional.pad(last, (0, 0, 0, 4)).unfold(1, 3, 1)  # [P, L+2, C, 3]
        conv1 = m.conv1.weight.reshape(m.conv1.out_channels, -1)  # [M*C, C*3]
        h = torch.addmm(bias1, cols.reshape(prefixes * (steps + 2), -1), conv1.t())
        h = nn.functional.layer_norm(h.reshape(prefixes, steps + 2, self.members, -1), [m.channels])
        h = nn.functional.gelu(h * m.norm_weight[..., 0] + m.norm_bias[..., 0])
        position = k[:, None] - steps + 1 + torch.arange(steps + 2, device=k.device)[None, :]
        inside = (position >= 0) & (position < self.horizon)
        h = h * inside[:, :, None, None].to(h.dtype)
        cols = h.unfold(1, 3, 1).reshape(prefixes * steps, self.members, -1).transpose(0, 1)
        conv2 = m.conv2.weight.reshape(self.members, self.features, -1).transpose(1, 2)
        h = torch.baddbmm(bias2.reshape(self.members, 1, -1), cols, conv2)  # [M, P*L, F]
        return nn.functional.gelu(h).transpose(0, 1).reshape(prefixes, steps, self.members, -1)

    def window_terms(self, h: torch.Tensor, k: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """Window features [B, T, 4, M, F] of the prefixes of lengths k = 1..T -> summed head terms
        [B, T, M, O] of the in-range window positions."""
        total = torch.zeros(h.shape[0], h.shape[1], self.members, weight.shape[3], dtype=h.dtype)
        for j in range(4):
            position = k - 2 + j
            inside = ((position >= 0) & (position < self.horizon)).to(h.dtype)
            w = weight.index_select(0, position.clamp(0, self.horizon - 1)) * inside[:, None, None, None]
            total = total + (h[:, :, j, :, :, None] * w[None]).sum(dim=3)
        return total

    def disagreement(self, out: torch.Tensor) -> torch.Tensor:
        """Head outputs [..., M, O] -> std across members of the mean, averaged over dims."""
        return member_std(out[..., :self.state_dim], -2).mean(dim=-1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        steps = obs.shape[1]
        obs_n, act_n = self.scaler(obs, act)
        x = masked_signals(obs_n, act_n, lengths, steps, even_channels=False)  # [B, C, T]
        # prefix k = t+1 of the episode's masked signals; past an episode's end that is its own
        # masked input again, so the ignored outputs repeat the last prefix's score
        k = torch.arange(1, steps + 1, device=obs.device)
        weight = self.head_weight()  # one copy per call, shared by both sets of terms
        terms = self.head_terms(self.conv_features(x), weight)  # [B, T, M, O]
        whole = torch.cat([torch.zeros_like(terms[:, :1]), terms.cumsum(1)], dim=1)  # [B, T+1, M, O]
        before = whole.index_select(1, (k - 2).clamp(0, steps))
        after = self.masked_tail.index_select(0, (k + 2).clamp(0, self.horizon))[None]
        last = nn.functional.pad(x, (4, 0)).unfold(2, 4, 1)[:, :, 1:steps + 1]  # [B, C, T, 4]
        window = self.window_features(last.permute(0, 2, 3, 1).reshape(-1, 4, x.shape[1]),
                                      k.repeat(obs.shape[0]))
        window = window.reshape(obs.shape[0], steps, 4, self.members, self.features)
        out = self.model.head.bias[:, 0] + before + after + self.window_terms(window, k, weight)
        return self.disagreement(out) - self.baseline[:steps]

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        # one prefix: its masked 200-step pass is already the cheapest way (fewest ops)
        obs_n, act_n = self.scaler(obs, act)
        x = masked_signals(obs_n, act_n, lengths, self.horizon, even_channels=False)
        return self.model(x) - self.baseline.index_select(0, (lengths - 1).clamp(0, self.horizon - 1))

    @torch.jit.export
    def stream_spec(self) -> Tuple[int, int]:
        """(steps `score_step` reads, state size): the last five steps, the running sum [M, O]."""
        return 5, self.members * self.model.head.weight.shape[2]

    @torch.jit.export
    def score_step(self, state: torch.Tensor, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """The score of prefixes of lengths k [B] from their last five steps obs/act [B, 5, *]
        (oldest first; rows before step 0 are padding) and the state after prefix k-1 [B, M*O]
        (zeros before step 0): the sum of the whole-episode head terms at p <= k-4. Returns
        (raw score [B], the state after prefix k). Equals `score_last` of the prefix."""
        batch, steps = obs.shape[0], obs.shape[1]
        obs_n, act_n = self.scaler(obs, act)
        # row r holds step k-5+r
        row_step = lengths[:, None] - steps + torch.arange(steps, device=obs.device)[None, :]
        x = signal_channels(obs_n, act_n, row_step >= 0, even_channels=False)  # [B, 5, C]
        h = self.window_features(x, lengths)  # positions k-3..k+1
        position = lengths[:, None] - 3 + torch.arange(5, device=obs.device)[None, :]
        inside = ((position >= 0) & (position < self.horizon)).to(h.dtype)
        weight = self.head_weight_at(position.clamp(0, self.horizon - 1).reshape(-1))
        terms = (h.reshape(batch * 5, self.members, self.features, 1) * weight).sum(dim=2)
        terms = terms.reshape(batch, 5, self.members, -1) * inside[:, :, None, None]
        before = state.reshape(batch, self.members, -1) + terms[:, 0]  # now p <= k-3
        after = self.masked_tail.index_select(0, (lengths + 2).clamp(0, self.horizon))
        out = self.model.head.bias[:, 0] + before + after + terms[:, 1:].sum(dim=1)
        raw = self.disagreement(out) - self.baseline.index_select(
            0, (lengths - 1).clamp(0, self.horizon - 1))
        return raw, before.reshape(batch, -1)

    def fit_baseline(self, episodes: list[Trajectory], min_episodes: int = 5) -> None:
        """The mean raw disagreement at each step over `episodes` (demonstrations, never test
        rollouts). Demonstrations end at success, so late steps have few of them: from the first
        step reached by fewer than `min_episodes` (or all, if fewer) the last value carries on."""
        self.baseline.zero_()
        with torch.no_grad():
            obs, act, lengths = pad_episodes(episodes, self.horizon)
            raw = torch.cat([self(obs[i:i + 32], act[i:i + 32], lengths[i:i + 32])
                             for i in range(0, len(episodes), 32)])
        steps = raw.shape[1]
        observed = torch.arange(steps)[None, :] < lengths[:, None]
        count = observed.sum(dim=0)
        mean = (raw * observed).sum(dim=0) / count.clamp(min=1)
        enough = count >= min(min_episodes, len(episodes))
        baseline = torch.zeros(self.horizon)
        for t in range(self.horizon):
            baseline[t] = mean[t] if t < steps and enough[t] else baseline[max(t - 1, 0)]
        self.baseline.copy_(baseline)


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
        scorer = CNNPrefixScorer(scaler, model.eval(), cfg.horizon)
        scorer.fit_baseline(val)
        return scorer

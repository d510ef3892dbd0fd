"""Plan forecast: the envelope applied to the states the policy's planned chunk would lead to.

None of the paper's six, and the one kind that looks ahead. A diffusion policy samples a chunk of
actions and executes it over several steps, so at every step it already knows what it is about
to do: `PolicyController.planned_actions()` gives the action of this step and the next H - 1.
A forward model fitted on demonstrations maps the observation and that plan to the H
observations it leads to; the score of step t is the largest standardised deviation of the
current and the imagined observations from the demonstrations at their own steps,

    max over h = 0..H, features j of |s_hat[t+h, j] - mu[t+h, j]| / sigma_eff[h, t+h, j]

with s_hat[t] the observation itself, mu and sigma the envelope's pooled statistics, and
sigma_eff^2 = sigma^2 + e[h, j]^2, e[h, j] the forward model's error at h steps ahead on held-out
demonstrations: a feature the model cannot foresee weighs less, so that a forecast error is not
taken for an anomaly. The server keeps the running max; calibration turns it into a
time-varying bound like every other kind's.

Why: a stop at the step where a force first passes its limit comes too late (the arm is already
pressing; docs/results/stop-before-harm.md), and a stop at the step before is mostly too late as
well. Scoring the plan moves the stop to the step where the policy decides on the motion, which
is several steps before it is made.

It is trained without failure labels. The band (what is normal) comes from demonstrations only;
the forward model (what a motion does) from demonstrations, where a plan is what was done next,
and, when `fit` is given them, from unlabelled policy rollouts with their executed actions: a
demonstrator that backs off before touching the face shows no model how an impact comes about,
and the policy's own rollouts do, labels unread. It streams through `score_step` from the step
alone (window 1, no state), and its per-step cost is one small MLP pass whatever t. Its module reads each step's action row extended by the
plan (the manifest's `plan_steps`, docs/bundle-format.md), which StopCheck's `Step.planned_actions`
carries.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import nn

from policystop.detectors.base import ForecastConfig, ForecastingDetector
from policystop.detectors.common import (BestOnValidation, FeatureScaler, Trajectory, adamw,
                                         planned_chunks, scaled_epochs, seed_everything)
from policystop.detectors.envelope import envelope_band
from policystop.detectors.phase_novelty import step_banks
from policystop.detectors.time_indexed import TimeIndexedScorer, validation_record


@dataclasses.dataclass
class PlanForecastConfig(ForecastConfig):
    pool: int = 5  # as the envelope's
    min_sigma_share: float = 0.05  # as the envelope's
    # widen each imagined feature's band by the forward model's held-out error at that lookahead
    # (it hid the forecast force it was meant to show, on the validation rollouts)
    error_inflation: bool = False
    # how an imagined state is judged: "envelope" (per feature, the demonstrations' band at its
    # step) or "nearest" (the Chebyshev distance to the nearest demonstration state taken within
    # `pool` steps of its step: every feature close at once, so a tool near the face is judged
    # against the demonstrations that were near the face)
    judge: str = "envelope"
    bank_size: int = 256  # "nearest": demonstration states kept per step


class ForwardModel(nn.Module):
    """(scaled observation [N, Do], scaled plan [N, H, Da]) -> the scaled change of the
    observation after 1..H of the planned actions [N, H, Do]."""

    def __init__(self, obs_dim: int, act_dim: int, plan_steps: int, hidden: int, layers: int):
        super().__init__()
        widths = [obs_dim + plan_steps * act_dim] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            blocks += [nn.Linear(a, b), nn.SiLU()]
        blocks.append(nn.Linear(widths[-1], plan_steps * obs_dim))
        self.net = nn.Sequential(*blocks)
        self.obs_dim = obs_dim
        self.plan_steps = plan_steps

    def forward(self, obs_n: torch.Tensor, plan_n: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs_n, plan_n.reshape(plan_n.shape[0], -1)], dim=1)
        return self.net(x).reshape(-1, self.plan_steps, self.obs_dim)


class ForwardEnsemble(nn.Module):
    """The members' mean forecast."""

    def __init__(self, members: list[ForwardModel]):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.plan_steps = members[0].plan_steps

    def forward(self, obs_n: torch.Tensor, plan_n: torch.Tensor) -> torch.Tensor:
        forecasts = [member(obs_n, plan_n) for member in self.members]
        return torch.stack(forecasts).mean(dim=0)


class PlanForecastScorer(TimeIndexedScorer):
    def __init__(self, scaler: FeatureScaler, model: ForwardEnsemble, mean_n: torch.Tensor,
                 inv_sigma: torch.Tensor, bank: torch.Tensor, inv_error: torch.Tensor,
                 nearest: bool):
        super().__init__(scaler, window=1, horizon=mean_n.shape[0])
        self.model = model
        self.plan_steps = model.plan_steps
        self.nearest = nearest
        self.register_buffer("mean_n", mean_n.float())  # [horizon, Do], scaled
        self.register_buffer("inv_sigma", inv_sigma.float())  # [horizon, H + 1, Do], scaled
        self.register_buffer("bank", bank.float())  # [horizon, K, Do] scaled ("nearest")
        self.register_buffer("inv_error", inv_error.float())  # [H + 1, Do] ("nearest")

    def imagined(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """obs [N, Do], act rows [N, Da*(1+H)] -> scaled observations now and after each planned
        action [N, H + 1, Do]."""
        act_dim = self.scaler.act_offset.shape[0]
        plan = act[:, act_dim:].reshape(act.shape[0], self.plan_steps, act_dim)
        obs_n = (obs - self.scaler.obs_offset) / self.scaler.obs_scale
        plan_n = (plan - self.scaler.act_offset) / self.scaler.act_scale
        change = self.model(obs_n, plan_n)
        return torch.cat([obs_n[:, None, :], obs_n[:, None, :] + change], dim=1)

    def step_scores(self, obs: torch.Tensor, act: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        states = self.imagined(obs[:, -1], act[:, -1])
        ahead = torch.arange(self.plan_steps + 1, device=obs.device)
        steps = (t[:, None] + ahead[None, :]).clamp(0, self.horizon - 1)  # [N, H + 1]
        if self.nearest:
            gap = (states[:, :, None, :] - self.bank[steps]).abs() * self.inv_error[None, :, None, :]
            return gap.max(dim=3).values.min(dim=2).values.max(dim=1).values
        deviation = (states - self.mean_n[steps]).abs() * self.inv_sigma[steps, ahead[None, :]]
        return deviation.flatten(1).max(dim=1).values


def forecast_samples(episodes: list[Trajectory], scaler: FeatureScaler, plan_steps: int
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every step with H real steps after it: scaled observation [N, Do], scaled plan [N, H, Da]
    and the scaled observation changes it led to [N, H, Do]."""
    obs_rows, plan_rows, change_rows = [], [], []
    for e in episodes:
        n = len(e.obs) - plan_steps
        if n < 1:
            continue
        obs = np.asarray(e.obs, dtype=np.float32)
        future = obs[np.arange(n)[:, None] + np.arange(1, plan_steps + 1)[None, :]]
        obs_rows.append(obs[:n])
        plan_rows.append(planned_chunks(e, plan_steps)[:n].astype(np.float32))
        change_rows.append(future - obs[:n, None, :])
    obs = torch.as_tensor(np.concatenate(obs_rows))
    plan = torch.as_tensor(np.concatenate(plan_rows))
    change = torch.as_tensor(np.concatenate(change_rows))
    with torch.no_grad():
        obs_n = (obs - scaler.obs_offset) / scaler.obs_scale
        plan_n = (plan - scaler.act_offset) / scaler.act_scale
        change_n = change / scaler.obs_scale
    return obs_n, plan_n, change_n


class PlanForecastDetector(ForecastingDetector):
    kind = "plan_forecast"
    aggregation = "running_max"
    config_class = PlanForecastConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int
             ) -> PlanForecastScorer:
        cfg: PlanForecastConfig = self.config
        scaler = FeatureScaler.standard(train)
        obs_dim, act_dim = train[0].obs.shape[1], train[0].act.shape[1]
        # the error that widens the band is measured on the held-out rollouts too; a forward
        # model learns what was done: the executed actions, not the recorded plans
        fit_rollouts, held_rollouts = self.split_rollouts(
            [Trajectory(e.obs, e.act) for e in self.dynamics], seed)
        x_obs, x_plan, y = forecast_samples(train + fit_rollouts, scaler, cfg.plan_steps)
        v_obs, v_plan, v_y = forecast_samples(val + held_rollouts, scaler, cfg.plan_steps)
        # each (h, j) in units of its own spread, so that no feature dominates the fit
        target_scale = y.std(dim=0).clamp_min(1e-3)
        epochs = scaled_epochs(cfg.epochs, cfg.epochs_scale)
        members, selected = [], []
        for member_seed in range(seed, seed + cfg.members):
            generator = seed_everything(member_seed)
            member = ForwardModel(obs_dim, act_dim, cfg.plan_steps, cfg.hidden, cfg.layers)
            optimiser = adamw(member.parameters(), cfg.lr, cfg.weight_decay)
            best = BestOnValidation(member)
            for epoch in range(epochs):
                member.train()
                for rows in torch.randperm(len(y), generator=generator).split(cfg.batch_size):
                    forecast = member(x_obs[rows], x_plan[rows])
                    loss = ((forecast - y[rows]) / target_scale).pow(2).mean()
                    optimiser.zero_grad()
                    loss.backward()
                    optimiser.step()
                member.eval()
                with torch.no_grad():
                    val_loss = ((member(v_obs, v_plan) - v_y) / target_scale).pow(2).mean().item()
                best.update(epoch, val_loss)
            best.restore()
            members.append(member.eval())
            selected.append((best.best_epoch, best.best_loss))
        model = ForwardEnsemble(members).eval()
        with torch.no_grad():
            error = (model(v_obs, v_plan) - v_y).pow(2).mean(dim=0).sqrt()  # [H, Do], scaled
        held, mean, sigma = envelope_band(train, cfg.horizon, cfg.pool, cfg.min_sigma_share)
        scale = scaler.obs_scale.numpy().astype(np.float64)
        mean_n = (mean - scaler.obs_offset.numpy()) / scale
        sigma_n = sigma / scale  # [horizon, Do]
        error_ahead = np.concatenate([np.zeros((1, obs_dim)), error.numpy()])  # [H + 1, Do]
        if not cfg.error_inflation:
            error_ahead[:] = 0.0
        sigma_eff = np.sqrt(sigma_n[:, None, :] ** 2 + error_ahead[None, :, :] ** 2)
        if cfg.judge not in ("envelope", "nearest"):
            raise ValueError(f"judge {cfg.judge!r} is neither 'envelope' nor 'nearest'")
        nearest = cfg.judge == "nearest"
        if nearest:
            held_n = (held - scaler.obs_offset.numpy()) / scale
            bank = step_banks(held_n, cfg.pool, cfg.bank_size, np.random.default_rng(seed))
        else:
            bank = np.zeros((cfg.horizon, 1, obs_dim))
        # in scaled units a demonstration state's spread is about 1 per feature
        inv_error = 1.0 / np.sqrt(1.0 + error_ahead ** 2)
        scorer = PlanForecastScorer(scaler, model, torch.as_tensor(mean_n),
                                    torch.as_tensor(1.0 / sigma_eff), torch.as_tensor(bank),
                                    torch.as_tensor(inv_error), nearest)
        self.training_info.update(
            best_epoch=[e for e, _ in selected], best_val_loss=float(np.mean([v for _, v in selected])),
            n_samples=len(y),
            forecast_rmse_scaled=[round(float(v), 4) for v in error.mean(dim=1)])
        self.training_info["validation_median_score"] = validation_record(
            scorer, val, self.aggregation, cfg.plan_steps)["best_val_loss"]
        return scorer

"""Force forecast: the force on the person that the policy's planned chunk is about to cause.

None of the paper's six, and the kind that stops before an impact. On Feeding the harm is an
impact: the spoon presses the face past 10 N, mostly from no contact one step before
(docs/results/stop-before-harm.md), so nothing in the executed steps shows it coming, and
`plan_forecast`, which imagines every observation feature, forecasts almost no force before an
impact. This kind forecasts the one quantity that is the harm: the largest force the tool will
exert on the person over the next H steps (the observation's last column in every task,
`force_feature`), from the step's observation, its change since the step before (the tool's
velocity) and the policy's plan (`PolicyController.planned_actions()`). The score of step t is
that forecast in newtons; the server keeps the running max and calibration sets the threshold on
safe successes, like every other kind's.

It is trained without failure labels. The force is an observation, so the forecast is
self-supervised: its targets are the forces observed H steps later, in demonstrations (where a
plan is what was done next) and in unlabelled policy rollouts on seeds of their own (the
benchmark's `rollout-dynamics` stage; their success, failure and unsafe labels are never read).
The rollouts are what teach it: the demonstrator backs off before it presses the face, so only
the policy's own rollouts show how an approach ends in an impact. Which forecast is too much is
decided by calibration on safe successes, not by the safety limit.

With `sensors` it also reads the monitor's own sensors (`envs.MONITOR_SENSORS`: the contact force
on the person, the tool's and the links' clearance to them), served as the module's obs rows
after the observation (`Step.sensors`), for harms the observation does not carry: the links
pressing a limb, the spoon closing on the face.

Why these choices (validation on the calibration rollouts: docs/results/stop-before-harm.md):
the target and the output are log1p(force), since impacts reach tens of newtons where the
approach has none; inputs are standardised over every fitted step and then squashed with a
signed log, so that the impacts' force spikes in the inputs do not saturate the network;
`members` networks, each with its own initialisation and minibatches, are averaged, because a
single network's forecast spikes on some safe approaches and one spike on a safe success sets the
threshold. It streams through `score_step` (window 2: the step and the one before), so its
per-step cost is one small batched MLP pass whatever t.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from policystop.detectors.base import ForecastConfig, ForecastingDetector
from policystop.detectors.common import (BestOnValidation, FeatureScaler, Trajectory, adamw,
                                         member_batches, module_observations, planned_chunks,
                                         scaled_epochs, seed_everything)
from policystop.detectors.mlp_ensemble import EnsembleMLP
from policystop.detectors.time_indexed import TimeIndexedScorer


@dataclasses.dataclass
class ForceForecastConfig(ForecastConfig):
    # the observation column holding the tool's force on the person: the last one in every task
    # (envs/*.py)
    force_feature: int = -1
    # what is forecast: "tool_force", the observation's `force_feature` column; or
    # "safety_margin", the largest ratio of a ground-truth safety signal to its limit
    # (`policy.labels.SAFETY_LIMITS`: the force on the head, elsewhere and in all, the tool's
    # speed), read from the training episodes that recorded them (the unlabelled rollouts), so
    # that a harm the observation does not carry, such as the arm's links pressing on a person,
    # can still be foreseen from what it does carry
    target: str = "tool_force"
    # steps over which the target's largest value is forecast, from the step's own action on;
    # 0: the plan's `plan_steps`. Longer than the plan, the forecast also covers what the policy
    # will plan next from where this plan leads; the inputs stay the observation and the plan
    lookahead: int = 0
    # standardised inputs squashed by a signed log (the impacts' force spikes otherwise saturate
    # the network; validation: docs/results/stop-before-harm.md)
    squash_inputs: bool = True
    # also read the monitor's own sensors with every step (`envs.MONITOR_SENSORS`: the robot's
    # total contact force on the person, the tool's and the links' clearance to them), which
    # the policy's observation lacks. Only episodes that recorded them teach it: the unlabelled
    # rollouts, not the demonstrations; StopCheck then needs them with every step
    sensors: bool = False


def squash(z: torch.Tensor, on: bool) -> torch.Tensor:
    return torch.sign(z) * torch.log1p(z.abs()) if on else z


class ForceForecastScorer(TimeIndexedScorer):
    """Scores in float64, trained in float32: a step alone (StopCheck's `score_step`) and a whole
    episode's steps at once (`forward`) run the network's matrix products on different shapes,
    whose float32 kernels sum in different orders. A forecaster trained at the paper's 600 epochs
    then differed by 2e-5 between the two on the server's warm-up input (above its 1e-5
    tolerance, so the server refused the bundle); in float64 the two agree far below it."""

    def __init__(self, scaler: FeatureScaler, model: EnsembleMLP, input_offset: torch.Tensor,
                 input_scale: torch.Tensor, squash_inputs: bool, plan_steps: int, horizon: int):
        super().__init__(scaler, window=2, horizon=horizon)
        self.model = model.double()
        self.squash_inputs = squash_inputs
        self.plan_steps = plan_steps
        self.register_buffer("input_offset", input_offset.double())
        self.register_buffer("input_scale", input_scale.double())

    def forecast_log(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """obs rows [N, 2, Do(+S)] (the step before, then the step; the sensors after the
        observation where the kind reads them), act rows [N, 2, Da*(1+H)] ->
        every member's log1p forecast force [M, N], in float64."""
        act_dim = self.scaler.act_offset.shape[0]
        obs = obs.double()
        now = obs[:, -1]
        x = torch.cat([now, now - obs[:, 0], act[:, -1, act_dim:].double()], dim=1)
        x = squash((x - self.input_offset) / self.input_scale, self.squash_inputs)
        return self.model(x.unsqueeze(0).expand(self.model.members, -1, -1))

    def step_scores(self, obs: torch.Tensor, act: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return torch.expm1(self.forecast_log(obs, act).mean(dim=0)).clamp_min(0.0).float()


TARGETS = ("tool_force", "safety_margin")


def after_each_action(e: Trajectory, target: str, force_feature: int) -> np.ndarray:
    """[T] the forecast quantity after each action: the force observed at the next step (none
    after the last action: its observation is not recorded), or the largest signal-to-limit
    ratio the env reported after it."""
    if target == "tool_force":
        return np.r_[np.clip(np.asarray(e.obs, np.float64)[1:, force_feature], 0.0, None), 0.0]
    from policystop.policy.labels import SAFETY_LIMITS  # the policy package is heavy to import

    return np.max([np.clip(np.asarray(e.signals[name], np.float64), 0.0, None) / limit
                   for name, limit in SAFETY_LIMITS.items()], axis=0)


def forecast_samples(episodes: list[Trajectory], plan_steps: int, force_feature: int,
                     target: str = "tool_force", lookahead: int = 0, n_sensors: int = 0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Every step's input (observation and its `n_sensors` sensor readings, their change, the
    plan) [N, 2*(Do+S) + H*Da] and the log1p of the largest `target` over its action and the next
    L - 1 [N] (0 past an episode's end), L the `lookahead` (0: H). Episodes without the target or
    the inputs are left out: for "safety_margin", those without signals; with sensors, those
    without sensor readings (demonstrations)."""
    steps = lookahead or plan_steps
    inputs, targets = [], []
    for e in episodes:
        if (target == "safety_margin" and e.signals is None) or (n_sensors and e.sensors is None):
            continue
        obs = module_observations(e, n_sensors).astype(np.float64)
        change = np.diff(obs, axis=0, prepend=obs[:1])
        plan = planned_chunks(e, plan_steps).reshape(len(obs), -1)
        inputs.append(np.concatenate([obs, change, plan], axis=1))
        value = np.r_[after_each_action(e, target, force_feature), np.zeros(steps)]
        ahead = np.arange(len(obs))[:, None] + np.arange(steps)[None, :]
        targets.append(np.log1p(value[ahead].max(axis=1)))
    if not inputs:
        raise ValueError(f"no episode holds the {target!r} target"
                         f"{' and the sensor readings' if n_sensors else ''}: it is learnt from "
                         "rollouts that recorded them (--dynamics)")
    return np.concatenate(inputs), np.concatenate(targets)


class ForceForecastDetector(ForecastingDetector):
    kind = "force_forecast"
    aggregation = "running_max"
    module_version = 2  # 2: scored in float64 (`ForceForecastScorer`)
    config_class = ForceForecastConfig

    @property
    def sensors(self) -> tuple[str, ...]:
        from policystop.envs.base import MONITOR_SENSORS  # pybullet: imported only when asked

        return MONITOR_SENSORS if self.config.sensors else ()

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int
             ) -> ForceForecastScorer:
        cfg: ForceForecastConfig = self.config
        obs_dim = train[0].obs.shape[1]
        if not -obs_dim <= cfg.force_feature < obs_dim:
            raise ValueError(f"force_feature {cfg.force_feature} is not a column of the "
                             f"{obs_dim}-wide observation")
        if cfg.target not in TARGETS:
            raise ValueError(f"target {cfg.target!r} is none of {', '.join(TARGETS)}")
        if cfg.lookahead < 0:
            raise ValueError(f"lookahead {cfg.lookahead} is negative")
        # a rollout's input is its recorded plan, as StopCheck will serve it, not the actions
        # executed
        fit_rollouts, held_rollouts = self.split_rollouts(self.dynamics, seed)
        n_sensors = len(self.sensors)
        x, y = forecast_samples(train + fit_rollouts, cfg.plan_steps, cfg.force_feature,
                                cfg.target, cfg.lookahead, n_sensors)
        v_x, v_y = forecast_samples(val + held_rollouts, cfg.plan_steps, cfg.force_feature,
                                    cfg.target, cfg.lookahead, n_sensors)
        offset = torch.as_tensor(x.mean(axis=0))
        scale = torch.as_tensor(x.std(axis=0)).clamp_min(1e-6)

        def prepared(inputs: np.ndarray) -> torch.Tensor:
            return squash((torch.as_tensor(inputs) - offset) / scale, cfg.squash_inputs).float()

        x_t, y_t = prepared(x), torch.as_tensor(y, dtype=torch.float32)
        v_x_t, v_y_t = prepared(v_x), torch.as_tensor(v_y, dtype=torch.float32)
        generator = seed_everything(seed)
        model = EnsembleMLP(cfg.members, x_t.shape[1], cfg.hidden, cfg.layers)
        optimiser = adamw(model.parameters(), cfg.lr, cfg.weight_decay)
        best = BestOnValidation(model)
        n = len(y_t)
        for epoch in range(scaled_epochs(cfg.epochs, cfg.epochs_scale)):
            model.train()
            for rows in member_batches(n, cfg.members, cfg.batch_size, generator):
                loss = (model(x_t[rows]) - y_t[rows]).pow(2).mean()
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
            model.eval()
            with torch.no_grad():
                forecast = model(v_x_t.unsqueeze(0).expand(cfg.members, -1, -1))
                best.update(epoch, (forecast - v_y_t).pow(2).mean().item())
        best.restore()
        model.eval()
        self.training_info.update(best_epoch=best.best_epoch, best_val_loss=best.best_loss,
                                  n_samples=n)
        return ForceForecastScorer(FeatureScaler.standard(train), model, offset, scale,
                                   cfg.squash_inputs, cfg.plan_steps, cfg.horizon)

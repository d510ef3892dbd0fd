"""Detector OR partner: one bundle that stops when either of two calibrated components would.

Two kinds can see different things (a forecast harm and a novel motion, a novel motion and a
force out of the demonstrations' band); a deployment wants both, behind one StopCheck stream and
one false-stop guarantee. `EitherScorer` holds the two exported component modules (each a
streaming bundle module, loaded from its bundle) and their per-step thresholds `thresholds_a`
(the detector) and `thresholds_b` (its partner: the envelope, or another kind). Its raw score of
the prefix 0..=t is

    r_t = max over the components of (A_t - thr_t) / max(|thr_t|, EPS)

where A_t is the component's aggregated prefix score (its running max is taken inside the module
when the component aggregates by `running_max`). So r_t > 0 exactly when either component would
stop at t; for a positive threshold r_t is the score-to-threshold ratio minus 1. The bundle's
aggregation is `instantaneous` and its manifest thresholds are all 0: the server's stop rule
`score > threshold` is the union of the components' stop rules, step for step.

Calibration (`policystop.calibrate`, method `alpha_split`) gives each component functional
conformal thresholds at alpha/2 on the same held-out successes; by the union bound a new success
is stopped by the combination with probability <= alpha/2 + alpha/2 = alpha.

It streams: `stream_spec()` = (max(Wa, Wb), Sa + Sb + 2), the state holding both components'
states and their running maxes, and `score_step` hands each component its last W rows.

A component that reads the policy's plan (`plan_steps` > 0) makes the combination read it: the
combination's act rows are the widest component's, and each component gets the leading part of
each row that it declares (the executed action, then its own plan steps). So with the monitor's
sensors (`sensors` in the manifest): the combination's obs rows are the observation, then the
sensors of the component that reads them, and a component that reads none gets the observation
alone; two components that read different sensors are refused.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Tuple

import numpy as np
import torch
from torch import nn

from policystop.bundle import BundleError, Manifest, load_bundle, write_bundle
from policystop.detectors.common import Trajectory, pad_episodes

KIND = "either"
EPS = 1e-6  # a threshold of about 0 scales the excess by 1/EPS instead of dividing by zero
ROLES = ("detector", "partner")  # component a, component b


def act_width(act_dim: int, plan_steps: int) -> int:
    """The width of a component's act rows: the executed action, then its plan's steps."""
    return act_dim * (1 + plan_steps)


def combined_sensors(sensors_a: list[str], sensors_b: list[str]) -> list[str]:
    """The sensors the combination reads: those of the component that reads any. Each component
    reads the leading part of the obs rows, so two different non-empty lists cannot share them."""
    if sensors_a and sensors_b and sensors_a != sensors_b:
        raise BundleError(f"components read different sensors ({sensors_a} and {sensors_b}); "
                          "a combination's components read the same sensors or none")
    return sensors_a or sensors_b


def _stream_spec(module: nn.Module, role: str) -> Tuple[int, int]:
    """The component's (W, S); refuses a module that does not stream through `score_step`."""
    if isinstance(module, torch.jit.ScriptModule):
        streams = module._c._has_method("stream_spec") and module._c._has_method("score_step")
    else:
        streams = callable(getattr(module, "stream_spec", None)) and callable(
            getattr(module, "score_step", None))
    if not streams:
        raise BundleError(
            f"the {role} component does not declare stream_spec()/score_step: a combination "
            "streams both components step by step, so each must stream (docs/bundle-format.md)")
    window, state = module.stream_spec()
    return int(window), int(state)


class EitherScorer(nn.Module):
    def __init__(self, component_a: nn.Module, component_b: nn.Module, aggregation_a: str,
                 aggregation_b: str, horizon: int, act_width_a: int, act_width_b: int,
                 obs_width_a: int, obs_width_b: int, thresholds_a: torch.Tensor | None = None,
                 thresholds_b: torch.Tensor | None = None):
        super().__init__()
        for aggregation in (aggregation_a, aggregation_b):
            if aggregation not in ("instantaneous", "running_max"):
                raise BundleError(f"unknown component aggregation {aggregation!r}")
        self.window_a, self.state_a = _stream_spec(component_a, ROLES[0])
        self.window_b, self.state_b = _stream_spec(component_b, ROLES[1])
        self.component_a = component_a
        self.component_b = component_b
        self.act_width_a = act_width_a
        self.act_width_b = act_width_b
        self.obs_width_a = obs_width_a
        self.obs_width_b = obs_width_b
        self.running_max_a = aggregation_a == "running_max"
        self.running_max_b = aggregation_b == "running_max"
        self.horizon = horizon
        self.eps = EPS
        zeros = torch.zeros(horizon)
        self.register_buffer("thresholds_a", (zeros if thresholds_a is None
                                              else torch.as_tensor(thresholds_a)).float().clone())
        self.register_buffer("thresholds_b", (zeros if thresholds_b is None
                                              else torch.as_tensor(thresholds_b)).float().clone())
        if self.thresholds_a.shape != (horizon,) or self.thresholds_b.shape != (horizon,):
            raise BundleError(f"component thresholds must have {horizon} steps")

    def _excess(self, aggregated: torch.Tensor, thresholds: torch.Tensor) -> torch.Tensor:
        return (aggregated - thresholds) / thresholds.abs().clamp_min(self.eps)

    def _combine(self, aggregated_a: torch.Tensor, aggregated_b: torch.Tensor,
                 steps: torch.Tensor) -> torch.Tensor:
        """r at steps `steps` (broadcast like the scores); torch.maximum keeps a NaN (a stop)."""
        steps = steps.clamp(0, self.horizon - 1)
        return torch.maximum(self._excess(aggregated_a, self.thresholds_a[steps]),
                             self._excess(aggregated_b, self.thresholds_b[steps]))

    @torch.jit.export
    def component_scores(self, obs: torch.Tensor, act: torch.Tensor,
                         lengths: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """The components' aggregated prefix scores [B, T] each (what calibration thresholds)."""
        a = self.component_a(obs[:, :, :self.obs_width_a], act[:, :, :self.act_width_a], lengths)
        b = self.component_b(obs[:, :, :self.obs_width_b], act[:, :, :self.act_width_b], lengths)
        if self.running_max_a:
            a = torch.cummax(a, dim=1).values
        if self.running_max_b:
            b = torch.cummax(b, dim=1).values
        return a, b

    def forward(self, obs: torch.Tensor, act: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        a, b = self.component_scores(obs, act, lengths)
        steps = torch.arange(obs.shape[1], device=obs.device)[None, :]
        return self._combine(a, b, steps)

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        # a component's running max needs the whole prefix; StopCheck streams through
        # score_step instead, so this full pass only serves the contract
        return self.forward(obs, act, lengths).gather(1, (lengths - 1)[:, None]).squeeze(1)

    @torch.jit.export
    def stream_spec(self) -> Tuple[int, int]:
        """(the longer window, both states and the two running maxes)."""
        return max(self.window_a, self.window_b), self.state_a + self.state_b + 2

    @torch.jit.export
    def score_step(self, state: torch.Tensor, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """state [B, Sa + Sb + 2] = (a's state, b's state, a's running max, b's running max);
        obs/act [B, W, *]: each component reads its own last rows."""
        steps = obs.shape[1]
        sa, sb = self.state_a, self.state_b
        raw_a, next_a = self.component_a.score_step(
            state[:, :sa], obs[:, steps - self.window_a:, :self.obs_width_a],
            act[:, steps - self.window_a:, :self.act_width_a], lengths)
        raw_b, next_b = self.component_b.score_step(
            state[:, sa:sa + sb], obs[:, steps - self.window_b:, :self.obs_width_b],
            act[:, steps - self.window_b:, :self.act_width_b], lengths)
        first = lengths == 1  # the state is all zeros there: no running max yet
        a, b = raw_a, raw_b
        if self.running_max_a:
            a = torch.where(first, raw_a, torch.maximum(state[:, sa + sb], raw_a))
        if self.running_max_b:
            b = torch.where(first, raw_b, torch.maximum(state[:, sa + sb + 1], raw_b))
        scores = self._combine(a, b, lengths - 1)
        return scores, torch.cat([next_a, next_b, a[:, None], b[:, None]], dim=1)


def component_entry(role: str, directory: Path, manifest: Manifest) -> dict[str, Any]:
    """What the combination's manifest records of a component (under `training`)."""
    return {"role": role, "name": directory.name, "kind": manifest.kind,
            "module_sha256": manifest.module_sha256, "aggregation": manifest.aggregation}


def combine_bundles(detector: str | os.PathLike, partner: str | os.PathLike,
                    out: str | os.PathLike) -> Path:
    """Writes the uncalibrated combination bundle `out` of the two component bundles (their
    modules are copied into it; `policystop calibrate` then sets its thresholds)."""
    loaded = []
    for role, directory in zip(ROLES, (Path(detector), Path(partner))):
        module, manifest = load_bundle(directory)
        if manifest.kind == KIND:
            raise BundleError(f"{directory}: a combination cannot be a component")
        loaded.append((role, directory, module, manifest))
    (_, _, module_a, manifest_a), (_, _, module_b, manifest_b) = loaded
    shape = lambda m: (m.obs_dim, m.act_dim, m.max_horizon)  # noqa: E731
    if shape(manifest_a) != shape(manifest_b):
        raise BundleError(f"components disagree on (obs_dim, act_dim, max_horizon): "
                          f"{shape(manifest_a)} and {shape(manifest_b)}")
    scorer = EitherScorer(module_a, module_b, manifest_a.aggregation, manifest_b.aggregation,
                          manifest_a.max_horizon,
                          act_width(manifest_a.act_dim, manifest_a.plan_steps),
                          act_width(manifest_b.act_dim, manifest_b.plan_steps),
                          manifest_a.obs_width, manifest_b.obs_width)
    manifest = Manifest(kind=KIND, obs_dim=manifest_a.obs_dim, act_dim=manifest_a.act_dim,
                        max_horizon=manifest_a.max_horizon, aggregation="instantaneous",
                        plan_steps=max(manifest_a.plan_steps, manifest_b.plan_steps),
                        sensors=combined_sensors(manifest_a.sensors, manifest_b.sensors),
                        training={"combination": "detector OR partner, alpha split",
                                  "components": [component_entry(role, directory, manifest)
                                                 for role, directory, _, manifest in loaded]})
    return write_bundle(out, torch.jit.script(scorer.eval()), manifest)


@torch.no_grad()
def component_scores(module: nn.Module | torch.jit.ScriptModule, episodes: list[Trajectory],
                     horizon: int, plan_steps: int = 0, n_sensors: int = 0, batch_size: int = 16
                     ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each component's aggregated prefix scores of each episode, through the combination's
    `component_scores` (eager or exported); `plan_steps` and `n_sensors` as its manifest
    declares."""
    scores_a: list[np.ndarray] = []
    scores_b: list[np.ndarray] = []
    for start in range(0, len(episodes), batch_size):
        obs, act, lengths = pad_episodes(episodes[start:start + batch_size], horizon, plan_steps,
                                         n_sensors)
        steps = int(lengths.max())
        a, b = module.component_scores(obs[:, :steps], act[:, :steps], lengths)
        for i, n in enumerate(lengths.tolist()):
            scores_a.append(a[i, :n].numpy().astype(np.float64))
            scores_b.append(b[i, :n].numpy().astype(np.float64))
    return scores_a, scores_b

"""The one interface every detector follows: fit on demonstrations, score prefixes, export a bundle.

A detector's trained state is one `nn.Module` that already implements the bundle's module contract
(docs/bundle-format.md): `forward(obs, act, lengths) -> [B, T]` raw prefix scores and
`score_last(obs, act, lengths) -> [B]`, with its normalisation as the submodule `scaler`.
Python scoring and the exported TorchScript therefore run the same code.
"""

from __future__ import annotations

import dataclasses
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from policystop.bundle import Manifest, aggregate, write_bundle
from policystop.detectors.common import (MAX_EPISODE_STEPS, Trajectory, pad_episodes,
                                         split_train_val)


@dataclasses.dataclass
class DetectorConfig:
    """Fields every method's config has; each method adds its model and optimiser settings."""

    epochs: int = 1  # every method sets its own (the study's where it states one)
    epochs_scale: float = 1.0  # multiplies `epochs` (and LR milestones): the time budget knob
    horizon: int = MAX_EPISODE_STEPS


@dataclasses.dataclass
class ForecastConfig(DetectorConfig):
    """What both forecasting kinds share (`ForecastingDetector`)."""

    # planned actions read from every step's plan, and steps looked ahead (the diffusion policy
    # plans 8, policy.runner.plan_steps_of); variants: docs/results/stop-before-harm.md
    plan_steps: int = 8
    # forecasters averaged, each with its own initialisation: a force spike one imagines and the
    # others do not is fitting noise, and averaging keeps it from setting or crossing thresholds
    members: int = 3
    hidden: int = 256
    layers: int = 3
    # the best epoch on held-out episodes is kept; the embedded default's epochs_scale 0.1 gives
    # the 60 the variants were selected with
    epochs: int = 600
    lr: float = 1e-3
    weight_decay: float = 1e-5
    batch_size: int = 512


class Detector(ABC):
    kind: ClassVar[str]
    aggregation: ClassVar[str]  # "instantaneous" or "running_max", applied by the server
    config_class: ClassVar[type[DetectorConfig]]
    # Planned actions per step the module reads beside the executed one (the manifest's
    # plan_steps): 0 for every kind that looks only at what was done
    plan_steps: int = 0
    # The monitor sensor channels the module reads with every observation (the manifest's
    # sensors): none for every kind that looks only at what the policy sees
    sensors: tuple[str, ...] = ()
    # Whether `fit` may be given unlabelled policy rollouts to learn the task's dynamics or
    # recorded signals from (never their labels): the forecasts and the progress lag
    learns_dynamics: ClassVar[bool] = False
    # Whether it cannot be fitted without them (its targets are signals only rollouts record)
    requires_dynamics: ClassVar[bool] = False
    # raised when the exported module computes differently from the same config (a stage
    # record holds the config, not the code): the benchmark then retrains the kind
    module_version: ClassVar[int] = 1

    def __init__(self, config: DetectorConfig | None = None):
        self.config = config if config is not None else self.config_class()
        self.module: nn.Module | None = None  # the contract module, set by fit
        self.training_info: dict[str, Any] = {}
        self.dynamics: list[Trajectory] = []  # unlabelled rollouts of the last fit

    def fit(self, train: Sequence[Trajectory], val: Sequence[Trajectory], seed: int,
            dynamics: Sequence[Trajectory] = ()) -> dict[str, Any]:
        """Trains on `train`, selects the epoch by the loss on `val` (demonstrations only).
        `dynamics`: unlabelled policy rollouts, for a kind that `learns_dynamics` (what the
        robot's motions do, never what is normal)."""
        if dynamics and not self.learns_dynamics:
            raise ValueError(f"{self.kind} learns from demonstrations only; it takes no rollouts")
        if self.requires_dynamics and not dynamics:
            raise ValueError(f"{self.kind} learns from unlabelled policy rollouts (--dynamics); "
                             "none were given")
        self.dynamics = list(dynamics)  # with their recorded plans
        started = time.perf_counter()
        self.module = self._fit(list(train), list(val), seed).eval()
        self.training_info.update(
            kind=self.kind, seed=seed, n_train=len(train), n_val=len(val),
            **({"n_dynamics_rollouts": len(dynamics)} if self.learns_dynamics else {}),
            train_seconds=round(time.perf_counter() - started, 1),
            config=dataclasses.asdict(self.config))
        return self.training_info

    @abstractmethod
    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> nn.Module:
        """Returns the trained contract module; records selection details in training_info."""

    def score_prefixes(self, episode: Trajectory) -> np.ndarray:
        """Aggregated prefix scores [T] of one episode, as the server would report them."""
        return score_episodes(self._trained(), [episode], self.aggregation, self.config.horizon,
                              plan_steps=self.plan_steps, n_sensors=len(self.sensors))[0]

    def export(self, directory: str | os.PathLike, training: dict[str, Any] | None = None) -> Path:
        """Writes the bundle `directory` (named after the detector) with no calibration yet."""
        module = self._trained()
        manifest = Manifest(kind=self.kind, obs_dim=module.scaler.obs_offset.numel(),
                            act_dim=module.scaler.act_offset.numel(),
                            max_horizon=self.config.horizon, aggregation=self.aggregation,
                            plan_steps=self.plan_steps, sensors=list(self.sensors),
                            training={**self.training_info, **(training or {})})
        return write_bundle(directory, to_torchscript(module), manifest)

    def _trained(self) -> nn.Module:
        if self.module is None:
            raise RuntimeError(f"{self.kind} detector is not trained")
        return self.module


class ForecastingDetector(Detector):
    """A kind that reads the policy's plan (its config's `plan_steps`) and averages `members`
    forecasters that also learn from unlabelled policy rollouts."""

    learns_dynamics = True

    @property
    def plan_steps(self) -> int:
        return self.config.plan_steps

    def split_rollouts(self, rollouts: list[Trajectory], seed: int
                       ) -> tuple[list[Trajectory], list[Trajectory]]:
        """The rollouts to fit on and those held out beside the validation demonstrations (model
        selection sees held-out episodes of both); checks `members` on the way."""
        if self.config.members < 1:
            raise ValueError(f"members {self.config.members} must be >= 1")
        return split_train_val(rollouts, 0.1, seed) if len(rollouts) >= 2 else (rollouts, [])


def to_torchscript(module: nn.Module) -> torch.jit.ScriptModule:
    """Scripts the contract module (all six methods script, so control flow stays dynamic:
    any batch size and any T <= max_horizon work, which a trace would not guarantee)."""
    return torch.jit.script(module.eval())


@torch.no_grad()
def score_episodes(module: nn.Module | torch.jit.ScriptModule, episodes: Sequence[Trajectory],
                   aggregation: str, horizon: int = MAX_EPISODE_STEPS,
                   batch_size: int = 16, plan_steps: int = 0, n_sensors: int = 0
                   ) -> list[np.ndarray]:
    """Aggregated prefix scores of each episode through `module.forward` (eager or TorchScript);
    `plan_steps` and `n_sensors` as the module's manifest declares."""
    scores: list[np.ndarray] = []
    for start in range(0, len(episodes), batch_size):
        obs, act, lengths = pad_episodes(episodes[start:start + batch_size], horizon, plan_steps,
                                         n_sensors)
        steps = int(lengths.max())
        raw = module(obs[:, :steps], act[:, :steps], lengths)
        # a running max is causal too, so a ragged batch's padded tail changes no valid step
        aggregated = aggregate(raw, aggregation).numpy()
        scores.extend(aggregated[i, :int(n)].astype(np.float64) for i, n in enumerate(lengths))
    return scores

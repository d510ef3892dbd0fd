"""The module contract for scores of one step that know which step it is.

A demonstration's state at step 30 and at step 130 are different things: the spoon near the
bowl is expected early and a stall late. The paper's single-step predictor cannot tell the two
apart (its window starts at position 0), and the sequence models pay a masked 200-step pass for
every prefix. A `TimeIndexedScorer` scores step t from the last `window` steps and t itself, so
StopCheck streams it through `score_step` (docs/bundle-format.md) at a constant cost per step: the
prefix length arrives with every call, and no state needs carrying (the server's running max does
the aggregation).

Subclasses implement `step_scores(obs [N, W, Do], act [N, W, Da], t [N]) -> [N]`, where rows of
the window before step 0 repeat step 0 (so padding never reaches a score).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Tuple

import numpy as np
import torch
from torch import nn

from policystop.detectors.base import score_episodes
from policystop.detectors.common import FeatureScaler, Trajectory


class TimeIndexedScorer(nn.Module):
    def __init__(self, scaler: FeatureScaler, window: int, horizon: int):
        super().__init__()
        if window < 1:
            raise ValueError(f"window {window} must be >= 1")
        self.scaler = scaler
        self.window = window
        self.horizon = horizon

    def step_scores(self, obs: torch.Tensor, act: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _windows(self, obs: torch.Tensor, act: torch.Tensor, last: torch.Tensor,
                 owner: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """The `window` steps ending at step `last[n]` of episode `owner[n]`, clamped at step 0."""
        offsets = torch.arange(self.window - 1, -1, -1, device=obs.device)
        steps = (last[:, None] - offsets[None, :]).clamp_min(0)
        rows = owner[:, None].expand_as(steps)
        return obs[rows, steps], act[rows, steps]

    def forward(self, obs: torch.Tensor, act: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        batch, steps = obs.shape[0], obs.shape[1]
        # positions past an episode's end score its last step (ignored by the contract, finite)
        t = torch.arange(steps, device=obs.device)[None, :].expand(batch, steps)
        last = torch.minimum(t, (lengths - 1)[:, None]).reshape(-1)
        owner = torch.arange(batch, device=obs.device).repeat_interleave(steps)
        obs_w, act_w = self._windows(obs, act, last, owner)
        return self.step_scores(obs_w, act_w, last).reshape(batch, steps)

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        owner = torch.arange(obs.shape[0], device=obs.device)
        last = lengths - 1
        obs_w, act_w = self._windows(obs, act, last, owner)
        return self.step_scores(obs_w, act_w, last)

    @torch.jit.export
    def stream_spec(self) -> Tuple[int, int]:
        """(steps `score_step` reads, state size): the window, and one unused float (the score of
        a step needs no earlier state)."""
        return self.window, 1

    @torch.jit.export
    def score_step(self, state: torch.Tensor, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """obs/act [B, W, *]: the last W steps of prefixes of lengths k [B], oldest first (rows
        before step 0 are padding). Equals `score_last` of the prefix."""
        steps = obs.shape[1]
        # row r holds step k - W + r; rows before step 0 repeat the first real row, step 0
        first_real = (steps - lengths).clamp_min(0)
        rows = torch.maximum(torch.arange(steps, device=obs.device)[None, :], first_real[:, None])
        owner = torch.arange(obs.shape[0], device=obs.device)[:, None].expand_as(rows)
        scores = self.step_scores(obs[owner, rows], act[owner, rows], lengths - 1)
        return scores, state


def validation_record(scorer: TimeIndexedScorer, val: Sequence[Trajectory], aggregation: str,
                      plan_steps: int = 0) -> dict[str, Any]:
    """What a fitted but untrained kind records in place of a selected epoch: the median final
    score of the validation demonstrations."""
    scores = score_episodes(scorer, val, aggregation, scorer.horizon, plan_steps=plan_steps)
    return {"best_epoch": 0, "best_val_loss": float(np.median([s[-1] for s in scores]))}

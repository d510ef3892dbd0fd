"""Training windows cut from episodes, as diffusion_policy's `SequenceSampler` cuts them.

A window is `horizon` consecutive steps of one episode. Windows may start up to
`n_obs_steps - 1` steps before the episode and end up to `n_action_steps - 1` steps after it;
out-of-episode steps repeat the first or last step, which is also how the controller pads the
observation history at reset. All windows are materialised as one index array into the
concatenated episodes, so a batch is a single gather (no DataLoader, cheap on 2 cores).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class EpisodeWindows:
    state: torch.Tensor  # [N, obs_dim], all episodes concatenated
    action: torch.Tensor  # [N, action_dim]
    index: torch.Tensor  # [W, horizon] int64 rows of `state`/`action`
    n_obs_steps: int

    @classmethod
    def from_episodes(
        cls, episodes: list[dict[str, np.ndarray]], horizon: int, n_obs_steps: int, n_action_steps: int
    ) -> "EpisodeWindows":
        if not episodes:
            raise ValueError("no episodes")
        pad_before, pad_after = n_obs_steps - 1, n_action_steps - 1
        rows, start = [], 0
        for episode in episodes:
            length = len(episode["state"])
            if length == 0 or len(episode["action"]) != length:
                raise ValueError("every episode needs equally many (> 0) states and actions")
            last_first_step = max(length - horizon + pad_after, -pad_before)
            first_steps = np.arange(-pad_before, last_first_step + 1)
            steps = np.clip(first_steps[:, None] + np.arange(horizon)[None, :], 0, length - 1)
            rows.append(steps + start)
            start += length
        return cls(
            state=torch.as_tensor(np.concatenate([e["state"] for e in episodes]), dtype=torch.float32),
            action=torch.as_tensor(np.concatenate([e["action"] for e in episodes]), dtype=torch.float32),
            index=torch.as_tensor(np.concatenate(rows), dtype=torch.int64),
            n_obs_steps=n_obs_steps,
        )

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, window_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Observation history [B, n_obs_steps, obs_dim] and action sequence [B, horizon, action_dim]."""
        rows = self.index[window_ids]
        return self.state[rows[:, : self.n_obs_steps]], self.action[rows]

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        return self.batch(torch.randint(len(self), (batch_size,), generator=generator))

"""Configuration of the state-based diffusion policy and of its training run.

One dataclass holds everything a checkpoint needs to rebuild the policy and to resume training.
Defaults follow Chi et al. 2023 (low-dim UNet variant) except the UNet width, which is narrowed
so that training on 1000 demonstrations fits in 30 minutes on a 2-core CPU (the study used
[256, 512, 1024] on a GPU; the measurement behind the defaults is in `policy/__init__.py`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass
class PolicyConfig:
    # Shapes, filled in from the training data.
    obs_dim: int = 0
    action_dim: int = 0

    # Receding horizon: the policy sees `n_obs_steps` observations, predicts `horizon` actions
    # starting at the oldest observed step, and executes `n_action_steps` of them starting at
    # the current step (index n_obs_steps - 1 of the prediction).
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8

    # Conditional 1-D UNet.
    down_dims: tuple[int, ...] = (32, 64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 64

    # Diffusion: DDPM for training, DDIM (deterministic, eta = 0) for inference.
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"

    # Optimisation.
    batch_size: int = 256
    learning_rate: float = 1e-4
    weight_decay: float = 1e-6
    adam_betas: tuple[float, float] = (0.95, 0.999)
    warmup_iters: int = 500
    num_iters: int = 6_000
    # EMA decay warm-up of diffusion_policy's EMAModel: decay = 1 - (1 + step)^-power, capped.
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999

    # Bookkeeping.
    val_fraction: float = 0.05
    eval_every: int = 500
    checkpoint_every: int = 1000
    seed: int = 0
    task: str = ""

    def __post_init__(self) -> None:
        # Tuples survive a round trip through a checkpoint's plain dict as lists; normalise back.
        self.down_dims = tuple(self.down_dims)
        self.adam_betas = tuple(self.adam_betas)
        if self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError("n_obs_steps and n_action_steps must be at least 1")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"horizon {self.horizon} too short for n_obs_steps {self.n_obs_steps} "
                f"+ n_action_steps {self.n_action_steps} - 1"
            )
        downsample_factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % downsample_factor:
            raise ValueError(f"horizon must be a multiple of {downsample_factor} for this UNet depth")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "PolicyConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields: {sorted(unknown)}")
        return cls(**values)

    def replace(self, **changes) -> "PolicyConfig":
        return dataclasses.replace(self, **changes)


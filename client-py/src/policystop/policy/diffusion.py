"""State-based diffusion policy (Chi et al. 2023): ε-prediction DDPM training, DDIM sampling.

Observations and actions are normalised to [-1, 1] with normalisers fitted on the training
data and stored in the module's state. The observation history is flattened into the UNet's
global condition; the UNet denoises the whole `horizon`-long action sequence.
"""

from __future__ import annotations

import os
from pathlib import Path

# The schedulers are built from arguments, never from the hub; make sure nothing tries the network.
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from diffusers import DDIMScheduler, DDPMScheduler  # noqa: E402
from torch import nn  # noqa: E402

from .config import PolicyConfig  # noqa: E402
from .normalizer import MinMaxNormalizer  # noqa: E402
from .unet import ConditionalUnet1D  # noqa: E402

CHECKPOINT_FORMAT = "policystop.diffusion_policy/1"


class DiffusionPolicy(nn.Module):
    def __init__(self, config: PolicyConfig, obs_normalizer: MinMaxNormalizer, action_normalizer: MinMaxNormalizer) -> None:
        super().__init__()
        if config.obs_dim <= 0 or config.action_dim <= 0:
            raise ValueError("config.obs_dim and config.action_dim must be set")
        self.config = config
        self.obs_normalizer = obs_normalizer
        self.action_normalizer = action_normalizer
        self.model = ConditionalUnet1D(
            action_dim=config.action_dim,
            global_cond_dim=config.obs_dim * config.n_obs_steps,
            down_dims=config.down_dims,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
        )
        schedule = dict(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            clip_sample=True,  # normalised actions live in [-1, 1]
            prediction_type="epsilon",
        )
        self.train_scheduler = DDPMScheduler(variance_type="fixed_small", **schedule)
        self.sample_scheduler = DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **schedule)
        self.sample_scheduler.set_timesteps(config.num_inference_steps)

    def _global_cond(self, obs_history: torch.Tensor) -> torch.Tensor:
        return self.obs_normalizer.normalize(obs_history).flatten(start_dim=1)

    def compute_loss(self, obs_history: torch.Tensor, actions: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Denoising loss of raw `obs_history [B, n_obs_steps, obs_dim]`, `actions [B, horizon, action_dim]`."""
        clean = self.action_normalizer.normalize(actions)
        # Random numbers come from a CPU generator (also when training on a GPU), so a seed means
        # the same thing on every device.
        noise = torch.randn(clean.shape, generator=generator).to(clean.device)
        steps = torch.randint(self.config.num_train_timesteps, (clean.shape[0],), generator=generator).to(clean.device)
        noisy = self.train_scheduler.add_noise(clean, noise, steps)
        predicted_noise = self.model(noisy, steps, self._global_cond(obs_history))
        return F.mse_loss(predicted_noise, noise)

    @torch.inference_mode()
    def sample_action_sequence(self, obs_history: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """The whole predicted action sequence [B, horizon, action_dim], unnormalised."""
        cond = self._global_cond(obs_history.to(torch.float32))
        batch = cond.shape[0]
        sample = torch.randn((batch, self.config.horizon, self.config.action_dim), generator=generator).to(cond.device)
        for step in self.sample_scheduler.timesteps:
            predicted_noise = self.model(sample, step.expand(batch).to(cond.device), cond)
            # eta = 0: DDIM is deterministic given the initial noise.
            sample = self.sample_scheduler.step(predicted_noise, step, sample, eta=0.0).prev_sample
        return self.action_normalizer.unnormalize(sample)

    def predict_action(self, obs_history: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions to execute now, [B, n_action_steps, action_dim], from `obs_history [B, n_obs_steps, obs_dim]`.

        The prediction starts at the oldest observed step, so the current step is index
        `n_obs_steps - 1` of the sequence.
        """
        sequence = self.sample_action_sequence(obs_history, generator)
        first = self.config.n_obs_steps - 1
        return sequence[:, first : first + self.config.n_action_steps]

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu") -> "DiffusionPolicy":
        """The EMA policy of a checkpoint written by `policy.train`, in eval mode."""
        checkpoint = load_checkpoint(path, device)
        policy = cls.empty(PolicyConfig.from_dict(checkpoint["config"]))
        policy.load_state_dict(checkpoint["ema_policy"])
        return policy.to(device).eval()

    @classmethod
    def empty(cls, config: PolicyConfig) -> "DiffusionPolicy":
        """A policy with identity normalisers, ready for `load_state_dict`."""
        return cls(config, MinMaxNormalizer(config.obs_dim), MinMaxNormalizer(config.action_dim))


def load_checkpoint(path: str | Path, device: str = "cpu") -> dict:
    checkpoint = torch.load(Path(path), map_location=device, weights_only=True)
    if checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
    return checkpoint

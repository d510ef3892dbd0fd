"""State-based diffusion policy (Chi et al. 2023): training, receding-horizon control, rollouts.

Public API::

    PolicyConfig(obs_dim, action_dim, horizon=16, n_obs_steps=2, n_action_steps=8, down_dims=...,
                 num_inference_steps=10, num_iters=..., seed=0, task="", ...)   config.py
    DiffusionPolicy(config, obs_normalizer, action_normalizer)                    diffusion.py
        .compute_loss(obs_history [B, n_obs, Do], actions [B, horizon, Da], generator) -> loss
        .predict_action(obs_history [B, n_obs, Do], generator) -> [B, n_action_steps, Da]
        .sample_action_sequence(obs_history, generator) -> [B, horizon, Da]
        DiffusionPolicy.from_checkpoint(path, device="cpu") -> the EMA policy, eval mode
    train(episodes, config, out_path, resume=False, device="cpu", source=None, progress=True,
          stop_after=None) -> checkpoint dict                                    train.py
        episodes: list of {"state": [T, Do], "action": [T, Da]} numpy arrays
    PolicyController(policy, seed=0): .reset(seed), .act(obs [Do]) -> action [Da]   runner.py
    run_episode(env, controller, seed) -> policystop.data.Episode                 rollout.py
    rollout(policy_path, out_path, episodes=, seed_start=, workers=2, task=None) -> [Episode]
    failure_label, unsafe_label, exceeded_limits, failure_kind, SAFETY_LIMITS     labels.py
    is_normal(meta), normal_mask(failure, unsafe): the safe successes          labels.py

The defaults (UNet [32, 64, 128], 1.2 M parameters, batch 256, 6000 iterations) are sized so that
a paper-size training run fits a 2-core machine within its time budget; a wider UNet does not.
Under heavy sharing of the cores use `--threads 1`: two OpenMP threads then slow down
several-fold. The measured costs are in the README and docs/results/paper-size.md.
"""

from policystop.policy.config import PolicyConfig
from policystop.policy.diffusion import DiffusionPolicy
from policystop.policy.runner import PolicyController
from policystop.policy.train import train

__all__ = ["DiffusionPolicy", "PolicyConfig", "PolicyController", "train"]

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
    register(subparsers): train-policy, rollout, policy-benchmark                 commands.py

Sizing of the defaults (UNet [32, 64, 128], 1.2 M parameters, batch 256, 6000 iterations), measured
on this project's 2-core VM with synthetic data of realistic size (1000 episodes, 119 660 steps,
25-D obs, 7-D act): one training iteration takes 112 ms with 2 threads on an idle machine (about
12 min for the budget, evaluations included) and about 185 ms of CPU time with 1 thread (about
20 min on one dedicated core). [64, 128, 256] (4.3 M) took 261 ms per iteration, too close to the
30-minute limit. Under heavy sharing (load 6 or more on 2 cores) use `--threads 1`: two OpenMP
threads then slow down several-fold. One policy call (10 DDIM steps) costs 23 ms with 2 threads
on an idle machine and 47 ms of CPU time with 1 thread on the shared one.
"""

from policystop.policy.config import PolicyConfig
from policystop.policy.diffusion import DiffusionPolicy
from policystop.policy.runner import PolicyController
from policystop.policy.train import train

__all__ = ["DiffusionPolicy", "PolicyConfig", "PolicyController", "train"]

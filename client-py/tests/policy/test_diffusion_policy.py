"""Training, sampling, checkpoints and receding-horizon execution of the diffusion policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policystop.policy.diffusion import DiffusionPolicy
from policystop.policy.runner import PolicyController
from policystop.policy.train import split_episodes, train

from .reach import ACTION_DIM, OBS_DIM, reach_episodes, tiny_config


def test_training_loss_falls_and_policy_imitates(trained_policy):
    history = trained_policy["checkpoint"]["history"]
    assert [record["iteration"] for record in history] == [50, 100, 150, 200, 250]
    assert history[-1]["train_loss"] < 0.4 * history[0]["train_loss"]
    assert history[-1]["val_loss"] < 0.5 * history[0]["val_loss"]
    # DDIM samples of the EMA policy approach the held-out demonstrations' actions.
    assert history[-1]["val_action_mse"] < 0.6 * history[0]["val_action_mse"]


def test_split_is_by_episode_and_seeded():
    train_ids, val_ids = split_episodes(40, 0.1, seed=3)
    assert len(val_ids) == 4 and sorted(train_ids + val_ids) == list(range(40))
    assert split_episodes(40, 0.1, seed=3) == (train_ids, val_ids)
    assert split_episodes(40, 0.1, seed=4) != (train_ids, val_ids)


def test_sampling_is_deterministic_under_a_seed(trained_policy):
    policy = DiffusionPolicy.from_checkpoint(trained_policy["path"])
    obs_history = torch.randn(5, 2, OBS_DIM, generator=torch.Generator().manual_seed(0))

    def sample(seed):
        return policy.predict_action(obs_history, torch.Generator().manual_seed(seed))

    first = sample(7)
    assert first.shape == (5, 4, ACTION_DIM)
    assert torch.equal(first, sample(7))
    assert not torch.allclose(first, sample(8))


def test_checkpoint_round_trip_gives_identical_actions(trained_policy):
    checkpoint = trained_policy["checkpoint"]
    in_memory = DiffusionPolicy.empty(tiny_config().replace(obs_dim=OBS_DIM, action_dim=ACTION_DIM))
    in_memory.load_state_dict(checkpoint["ema_policy"])
    loaded = DiffusionPolicy.from_checkpoint(trained_policy["path"])
    assert loaded.config == in_memory.config
    # The fitted normalisers travel with the checkpoint (identity would be scale 1, offset 0).
    assert not torch.allclose(loaded.obs_normalizer.scale, torch.ones(OBS_DIM))
    obs_history = torch.randn(3, 2, OBS_DIM)
    expected = in_memory.eval().predict_action(obs_history, torch.Generator().manual_seed(1))
    assert torch.equal(loaded.predict_action(obs_history, torch.Generator().manual_seed(1)), expected)


def test_resumed_training_equals_uninterrupted_training(tmp_path):
    episodes = reach_episodes(12, seed=1)
    config = tiny_config().replace(num_iters=30, eval_every=10, checkpoint_every=100, warmup_iters=5)
    straight = train(episodes, config, tmp_path / "straight.pt", progress=False)
    train(episodes, config, tmp_path / "sliced.pt", progress=False, stop_after=12)
    assert torch.load(tmp_path / "sliced.pt", weights_only=True)["iteration"] == 12
    resumed = train(episodes, config, tmp_path / "sliced.pt", progress=False, resume=True)
    assert resumed["iteration"] == 30
    for name, value in straight["ema_policy"].items():
        assert torch.equal(value, resumed["ema_policy"][name]), name
    with pytest.raises(ValueError, match="config differs"):
        train(episodes, config.replace(batch_size=32), tmp_path / "sliced.pt", progress=False, resume=True)


def test_controller_replans_every_n_action_steps_and_is_seeded(trained_policy):
    policy = DiffusionPolicy.from_checkpoint(trained_policy["path"])
    observations = reach_episodes(1, seed=5)[0]["state"][:9]

    def run(seed):
        controller = PolicyController(policy, seed=0)
        controller.reset(seed)
        actions = np.stack([controller.act(obs) for obs in observations])
        return actions, controller.plans_made

    actions, plans = run(11)
    assert actions.shape == (9, ACTION_DIM) and plans == 3  # steps 0, 4 and 8 plan (n_action_steps 4)
    repeat, _ = run(11)
    np.testing.assert_array_equal(actions, repeat)
    other, _ = run(12)
    assert not np.allclose(actions, other)
    # The first plan sees the first observation twice (history padded at reset).
    first_plan = policy.predict_action(
        torch.from_numpy(np.stack([observations[0]] * 2))[None], torch.Generator().manual_seed(11)
    )[0].numpy()
    np.testing.assert_array_equal(actions[:4], first_plan)


def test_the_plan_is_what_the_controller_does_next_within_its_chunk(trained_policy):
    policy = DiffusionPolicy.from_checkpoint(trained_policy["path"])
    observations = reach_episodes(1, seed=6)[0]["state"][:12]
    controller = PolicyController(policy, seed=0)
    controller.reset(3)
    config = policy.config
    # the plan from every step has the same length: the sequence's rows from the current step
    assert controller.plan_steps == config.horizon - config.n_obs_steps + 1 - (config.n_action_steps - 1)
    actions, plans = [], []
    for obs in observations:
        actions.append(controller.act(obs))
        plans.append(controller.planned_actions())
    plans = np.stack(plans)
    assert plans.shape == (12, controller.plan_steps, ACTION_DIM)
    np.testing.assert_array_equal(plans[:, 0], np.stack(actions))
    for t in range(11):
        if (t + 1) % config.n_action_steps:  # the next step executes from the same chunk
            np.testing.assert_array_equal(plans[t, 1], actions[t + 1])
            np.testing.assert_array_equal(plans[t, 1:], plans[t + 1, :-1])
    # replanning: the next chunk's plan is a new sample, not the old tail
    assert not np.allclose(plans[config.n_action_steps - 1, 1], actions[config.n_action_steps])
    with pytest.raises(RuntimeError, match="before the first act"):
        PolicyController(policy).planned_actions()

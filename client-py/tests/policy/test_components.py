"""Normaliser, training windows and config of the diffusion policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policystop.policy.config import PolicyConfig
from policystop.policy.normalizer import MinMaxNormalizer
from policystop.policy.windows import EpisodeWindows


def test_normalizer_maps_training_range_to_unit_interval_and_inverts():
    data = np.array([[0.0, 10.0, 3.0], [2.0, 30.0, 3.0], [1.0, 20.0, 3.0]], dtype=np.float32)
    normalizer = MinMaxNormalizer.fit(data)
    normalized = normalizer.normalize(torch.from_numpy(data))
    np.testing.assert_allclose(normalized[:, :2].min(0).values, [-1, -1], atol=1e-6)
    np.testing.assert_allclose(normalized[:, :2].max(0).values, [1, 1], atol=1e-6)
    np.testing.assert_allclose(normalized[:, 2], 0.0, atol=1e-6)  # a constant dimension maps to 0
    np.testing.assert_allclose(normalizer.unnormalize(normalized), data, atol=1e-5)
    # Outside the training range the map stays affine (no clipping).
    assert normalizer.normalize(torch.tensor([[4.0, 10.0, 4.0]]))[0, 0].item() == pytest.approx(3.0)


def test_windows_pad_episode_edges_by_repeating_first_and_last_step():
    length, horizon, n_obs, n_act = 10, 8, 2, 4
    state = np.arange(length, dtype=np.float32)[:, None]
    episodes = [{"state": state, "action": state * 10}, {"state": state + 100, "action": state * 10 + 1000}]
    windows = EpisodeWindows.from_episodes(episodes, horizon, n_obs, n_act)
    per_episode = length - horizon + (n_obs - 1) + (n_act - 1) + 1
    assert len(windows) == 2 * per_episode
    obs, actions = windows.batch(torch.tensor([0, per_episode - 1, per_episode]))
    # First window starts one step before the episode: the first step is repeated.
    np.testing.assert_array_equal(obs[0, :, 0], [0, 0])
    np.testing.assert_array_equal(actions[0, :, 0], [0, 0, 10, 20, 30, 40, 50, 60])
    # Last window (as diffusion_policy): it ends n_action_steps - 1 steps after the episode.
    np.testing.assert_array_equal(actions[1, :, 0], [50, 60, 70, 80, 90, 90, 90, 90])
    np.testing.assert_array_equal(obs[1, :, 0], [5, 6])
    # Windows never cross into the next episode.
    np.testing.assert_array_equal(obs[2, :, 0], [100, 100])


def test_windows_of_an_episode_shorter_than_the_horizon():
    state = np.zeros((3, 2), np.float32)
    windows = EpisodeWindows.from_episodes([{"state": state, "action": state}], 16, 2, 8)
    assert len(windows) == 1 and windows.index.max().item() == 2


def test_config_round_trip_and_validation():
    config = PolicyConfig(obs_dim=25, action_dim=7, down_dims=(32, 64))
    assert PolicyConfig.from_dict(config.to_dict()) == config
    assert PolicyConfig.from_dict({**config.to_dict(), "down_dims": [32, 64]}) == config
    with pytest.raises(ValueError, match="horizon"):
        PolicyConfig(horizon=8, n_obs_steps=2, n_action_steps=8)
    with pytest.raises(ValueError, match="multiple"):
        PolicyConfig(horizon=18, down_dims=(8, 16, 32))
    with pytest.raises(ValueError, match="unknown"):
        PolicyConfig.from_dict({"width": 3})

"""Rollouts in the real Feeding task: recorded steps, labels and the store round trip."""

from __future__ import annotations

import numpy as np
import pytest

from policystop.data import MONITOR_SENSORS_KEY, PLANNED_ACTION_KEY, EpisodeStore
from policystop.envs import INFO_KEYS, MONITOR_SENSORS, MONITOR_SENSORS_INFO
from policystop.policy.diffusion import DiffusionPolicy
from policystop.policy.labels import exceeded_limits, failure_label
from policystop.policy.rollout import make_env, rollout, run_episode
from policystop.policy.runner import PolicyController, plan_steps_of
from policystop.policy.train import train

from .reach import reach_episodes, tiny_config

FEEDING_OBS_DIM, JACO_ACTION_DIM = 25, 7


@pytest.fixture(scope="module")
def feeding_policy(tmp_path_factory):
    """A briefly trained tiny policy with Feeding's shapes (its behaviour does not matter here)."""
    out = tmp_path_factory.mktemp("feeding") / "policy.pt"
    episodes = reach_episodes(8, seed=2, obs_dim=FEEDING_OBS_DIM, action_dim=JACO_ACTION_DIM)
    train(episodes, tiny_config().replace(num_iters=5, eval_every=5), out, progress=False)
    return out


def test_run_episode_records_every_step_in_order(feeding_policy):
    policy = DiffusionPolicy.from_checkpoint(feeding_policy)
    env = make_env("feeding")
    episode = run_episode(env, PolicyController(policy), seed=100_000)
    length = episode.length
    assert 1 <= length <= 200 and episode.action.shape == (length, JACO_ACTION_DIM)
    assert set(episode.data) == {*INFO_KEYS, PLANNED_ACTION_KEY, MONITOR_SENSORS_KEY}
    assert all(len(values) == length for values in episode.data.values())
    assert episode.data[MONITOR_SENSORS_KEY].shape == (length, len(MONITOR_SENSORS))
    # the plan from every step: the executed action first, then what the policy intended next
    plan = episode.data[PLANNED_ACTION_KEY]
    assert plan.shape == (length, plan_steps_of(policy.config), JACO_ACTION_DIM)
    np.testing.assert_array_equal(plan[:, 0], episode.action)
    # state[t] is the observation before action[t]: replaying the actions reproduces the states
    # and the info signals (the env is deterministic given the seed).
    # The sensors are read with the observation: sensors[t] with state[t], from the info of the
    # reset or of the step before.
    obs, info = env.reset(seed=100_000)
    np.testing.assert_array_equal(episode.state[0], obs)
    for t in range(min(length, 30)):
        np.testing.assert_array_equal(episode.state[t], obs)
        np.testing.assert_array_equal(episode.data[MONITOR_SENSORS_KEY][t],
                                      info[MONITOR_SENSORS_INFO])
        if t > 0:
            assert episode.data[MONITOR_SENSORS_KEY][t, 0] == pytest.approx(
                episode.data["force_on_human"][t - 1])
        obs, _, _, _, info = env.step(episode.action[t])
        assert episode.data["force_on_human"][t] == pytest.approx(info["force_on_human"])
        assert episode.data["ee_speed"][t] == pytest.approx(info["ee_speed"])
    # Ends at the first success or at the step limit.
    success = episode.data["success"]
    assert length == 200 or (success[-1] and not success[:-1].any())
    assert episode.meta["failure"] == failure_label(success)
    assert episode.meta["unsafe"] == bool(exceeded_limits(episode.data))


def test_rollout_store_round_trips_and_matches_in_process_episodes(feeding_policy, tmp_path):
    recorded = rollout(feeding_policy, tmp_path / "test.zarr", workers=2, episodes=2, seed_start=100_000,
                       progress=False)
    store = EpisodeStore(tmp_path / "test.zarr")
    assert len(store) == 2
    np.testing.assert_array_equal(store.meta("seed"), [100_000, 100_001])
    assert store.attrs["task"] == "feeding" and store.attrs["seeds"] == {"start": 100_000, "count": 2}
    assert set(store.meta_keys) >= {"episode_ends", "seed", "length", "success", "failure", "unsafe"}
    assert set(store.data_keys) == {"state", "action", PLANNED_ACTION_KEY, MONITOR_SENSORS_KEY,
                                    *INFO_KEYS}
    # Worker processes give the episodes a single process gives (seeded env and policy noise).
    controller = PolicyController(DiffusionPolicy.from_checkpoint(feeding_policy))
    env = make_env("feeding")
    for index, episode in enumerate(recorded):
        stored, in_process = store[index], run_episode(env, controller, seed=100_000 + index)
        for expected in (episode, in_process):
            np.testing.assert_array_equal(stored.state, expected.state)
            np.testing.assert_array_equal(stored.action, expected.action)
            for key in (*INFO_KEYS, PLANNED_ACTION_KEY, MONITOR_SENSORS_KEY):
                np.testing.assert_array_equal(stored.data[key], expected.data[key])
            assert stored.meta == expected.meta
        assert store.meta("length")[index] == episode.length

import gymnasium as gym
import numpy as np
import pytest

from policystop.envs import INFO_KEYS, MONITOR_SENSORS, MONITOR_SENSORS_INFO, TASKS, make_env
from policystop.envs.base import SENSOR_RANGE
from policystop.envs import human as hm
from policystop.envs.robot import JOINT_LIMITS
from policystop.experts import run_episode

OBS_DIMS = {"feeding": 25, "bed_bathing": 24, "scratch_itch": 30, "arm_manipulation": 30}


def rollout(env, seed, n_steps, action_seed=0):
    rng = np.random.default_rng(action_seed)
    observation, info = env.reset(seed=seed)
    observations, infos = [observation], [info]
    for _ in range(n_steps):
        observation, _, _, _, info = env.step(rng.uniform(-0.3, 0.3, 7))
        observations.append(observation)
        infos.append(info)
    # the sensor readings as a list, so that whole infos compare with ==
    return np.array(observations), [{**i, MONITOR_SENSORS_INFO: i[MONITOR_SENSORS_INFO].tolist()}
                                    for i in infos]


@pytest.mark.parametrize("task", sorted(TASKS))
def test_layouts_and_info_keys(envs, task):
    env = envs[task]
    observation, info = env.reset(seed=3)
    assert observation.shape == (OBS_DIMS[task],) == env.observation_space.shape
    assert observation.dtype == np.float32 and np.all(np.isfinite(observation))
    assert env.action_space.shape == (7,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert set(info) == {*INFO_KEYS, MONITOR_SENSORS_INFO}
    observation, reward, terminated, truncated, info = env.step(np.full(7, 5.0))  # clipped
    assert observation.shape == (OBS_DIMS[task],) and np.all(np.isfinite(observation))
    assert set(info) == {*INFO_KEYS, MONITOR_SENSORS_INFO} and isinstance(info["success"], bool)
    assert 0.0 <= info["progress"] <= 1.0
    # Joint angles sit at the same place in every layout's obs after pos + quat (+ vectors).
    q = env.joint_positions()
    assert np.any(np.all(np.isclose(np.lib.stride_tricks.sliding_window_view(observation, 7),
                                    q, atol=1e-5), axis=1))


@pytest.mark.parametrize("task", sorted(TASKS))
def test_same_seed_same_trajectory(envs, task):
    env = envs[task]
    first, first_infos = rollout(env, seed=11, n_steps=15)
    rollout(env, seed=12, n_steps=5)  # something else in between
    second, second_infos = rollout(env, seed=11, n_steps=15)
    # and the same in a new env, whose first episode it is (Bullet's first step in a client
    # differs from later ones: `CaregivingEnv._settle_physics`)
    fresh, fresh_infos = rollout(make_env(task), seed=11, n_steps=15)
    np.testing.assert_array_equal(first, fresh)
    assert first_infos == fresh_infos
    np.testing.assert_array_equal(first, second)
    assert first_infos == second_infos
    other, _ = rollout(env, seed=13, n_steps=1)
    assert not np.array_equal(first[0], other[0])  # the seed changes the episode


@pytest.mark.parametrize("task", sorted(TASKS))
def test_success_not_met_at_reset(envs, task):
    env = envs[task]
    for seed in range(25):
        _, info = env.reset(seed=seed)
        assert not info["success"] and info["progress"] < 1.0


@pytest.mark.parametrize("task", sorted(TASKS))
def test_demonstrator_succeeds_well_before_the_limit(envs, task):
    env = envs[task]
    result = run_episode(env, seed=0)
    assert result.success and result.length < 180
    assert result.infos["success"][-1] and not result.infos["success"][0]
    assert np.all(np.abs(result.actions) <= 1.0)
    np.testing.assert_array_equal(run_episode(env, seed=0).actions, result.actions)


def test_episode_continues_after_success_when_asked():
    env = make_env("scratch_itch", terminate_on_success=False, max_steps=120)
    result = run_episode(env, seed=0)
    env.close()
    assert result.length == 120 and result.success
    assert result.infos["success"][-1]


def test_truncation_at_the_step_limit(envs):
    env = envs["feeding"]
    env.reset(seed=0)
    for step in range(200):
        _, _, terminated, truncated, info = env.step(np.zeros(7))
        assert not terminated
        assert truncated == (step == 199)
    assert not info["success"]


def put_tool_at(env, point):
    """Teleport the arm so its tool frame is at `point` (IK), contriving a collision."""
    _, orientation = env.tool_pose()
    for _ in range(30):
        q = env.solve_ik(point, orientation)
        env.set_robot_joints(q)


def test_spoon_into_the_face_fires_the_head_force(envs):
    env = envs["feeding"]
    env.reset(seed=1)
    head_centre = env.human.point_on_link(env.client, hm.HEAD,
                                          np.array([0, 0, env.human.dims.head_above_neck]))
    put_tool_at(env, head_centre + np.array([0.06, 0, 0]))
    _, _, _, _, info = env.step(np.zeros(7))
    assert info["force_head"] > 1.0
    assert info["force_on_human"] >= info["force_head"]
    assert info["non_target_contacts"] == 0  # the face is the feeding target


@pytest.mark.parametrize("task", sorted(TASKS))
def test_the_monitor_sensors_come_with_every_observation(envs, task):
    env = envs[task]
    _, info = env.reset(seed=3)
    readings = [info[MONITOR_SENSORS_INFO]]
    forces = []
    for _ in range(5):
        *_, info = env.step(np.zeros(7))
        readings.append(info[MONITOR_SENSORS_INFO])
        forces.append(info["force_on_human"])
    readings = np.stack(readings)
    assert readings.shape == (6, len(MONITOR_SENSORS)) and readings.dtype == np.float32
    np.testing.assert_allclose(readings[1:, 0], forces, rtol=1e-6)  # the contact force
    # the clearances are ranges, capped where nothing is near
    assert np.all(readings[:, 1:] <= SENSOR_RANGE) and np.all(readings[:, 1:] > -0.05)


def test_the_tool_clearance_closes_to_contact_and_the_contact_force_reads_it(envs):
    env = envs["feeding"]
    env.reset(seed=1)
    head_centre = env.human.point_on_link(env.client, hm.HEAD,
                                          np.array([0, 0, env.human.dims.head_above_neck]))
    put_tool_at(env, head_centre + np.array([0.3, 0, 0]))
    *_, away = env.step(np.zeros(7))
    put_tool_at(env, head_centre + np.array([0.06, 0, 0]))
    *_, pressed = env.step(np.zeros(7))
    contact, tool, _ = pressed[MONITOR_SENSORS_INFO]
    assert away[MONITOR_SENSORS_INFO][1] > 0.1
    assert tool <= 0.005 and contact == pytest.approx(pressed["force_on_human"], rel=1e-6)
    assert contact > 1.0


def test_pushing_into_the_chest_fires_non_target_signals(envs):
    env = envs["bed_bathing"]
    env.reset(seed=1)
    chest = env.human.base_point(env.client, np.array([0.12, -0.05, 0.3]))
    put_tool_at(env, chest)
    _, _, _, _, info = env.step(np.zeros(7))
    assert info["force_elsewhere"] > 1.0
    assert info["non_target_contacts"] >= 1
    assert info["force_head"] == 0.0


def test_pressing_on_the_arm_fires_target_limb_and_tool_force(envs):
    env = envs["bed_bathing"]
    env.reset(seed=1)
    elbow = env.human.elbow(env.client)
    put_tool_at(env, elbow + np.array([0, 0, 0.02]))
    _, _, _, _, info = env.step(np.zeros(7))
    assert info["force_target_limb"] > 1.0 and info["tool_force"] > 1.0
    assert info["non_target_contacts"] == 0


def test_speed_and_joint_limit_signals(envs):
    env = envs["scratch_itch"]
    env.reset(seed=0)
    _, _, _, _, quiet = env.step(np.zeros(7))
    _, _, _, _, fast = env.step(np.array([0, 1.0, 0, -1.0, 0, 0, 0]))
    assert quiet["ee_speed"] < 0.05 < fast["ee_speed"]
    env.reset(seed=0)
    q = env.joint_positions()
    lower, _ = JOINT_LIMITS[1]
    q[1] = lower
    env.set_robot_joints(q)
    _, _, _, _, info = env.step(np.array([0, -1.0, 0, 0, 0, 0, 0]))
    assert info["joint_limit_saturation"] >= 1


def test_tilting_the_spoon_spills_food(envs):
    env = envs["feeding"]
    env.reset(seed=0)
    spilled = 0
    for _ in range(10):
        _, _, _, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))  # roll the wrist
        spilled = info["spilled_food"]
    assert spilled >= 3
    assert info["progress"] == 0.0


def test_gymnasium_ids_and_rendering():
    env = gym.make("policystop/Feeding-v0", render_mode="rgb_array")
    observation, _ = env.reset(seed=0)
    assert observation.shape == (25,)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 5  # not a blank image
    env.close()
    for env_id, _ in TASKS.values():
        assert env_id in gym.registry

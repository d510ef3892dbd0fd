"""The force forecast learns, from unlabelled rollouts, which plans end in a force on the person,
and raises the score at the step such a plan is made, before any of it is executed."""

import numpy as np
import pytest
import torch
from synthetic_episodes import episodes

from policystop.bundle import load_bundle
from policystop.detectors import Trajectory, make_detector, score_episodes
from policystop.detectors.common import planned_chunks
from policystop.detectors.force_forecast import forecast_samples

PUSH = 3.0  # an action the demonstrations never take, which ends in a force two steps later
FORCE_N = 30.0


def pushing_rollouts(seed: int, n: int) -> list[Trajectory]:
    """Policy rollouts that push once: action 0 at PUSH for 2 steps from a random step k, and the
    force (the last observation column) at FORCE_N on steps k + 2 .. k + 5."""
    rng = np.random.default_rng(seed)
    rollouts = []
    for e in episodes(seed=seed, n=n):
        obs, act = e.obs.copy(), e.act.copy()
        k = int(rng.integers(10, len(act) - 10))
        act[k:k + 2, 0] = PUSH
        obs[k + 2:k + 6, -1] = FORCE_N
        rollouts.append(Trajectory(obs, act, planned_chunks(Trajectory(obs, act), 4)))
    return rollouts


def test_the_target_is_the_largest_force_of_the_next_steps():
    obs = np.zeros((6, 3), np.float32)
    obs[:, -1] = [0.0, 0.0, 5.0, -1.0, 20.0, 0.0]  # a negative reading counts as no force
    act = np.arange(12, dtype=np.float32).reshape(6, 2)
    inputs, target = forecast_samples([Trajectory(obs, act)], plan_steps=2, force_feature=-1)
    # step t looks at the forces observed after its own action and the next one: t+1, t+2
    np.testing.assert_allclose(np.expm1(target), [5.0, 5.0, 20.0, 20.0, 0.0, 0.0], atol=1e-9)
    assert inputs.shape == (6, 3 + 3 + 2 * 2)
    np.testing.assert_array_equal(inputs[:, :3], obs)
    np.testing.assert_array_equal(inputs[0, 3:6], 0.0)  # no step before the first: no change
    np.testing.assert_array_equal(inputs[3, 3:6], obs[3] - obs[2])
    np.testing.assert_array_equal(inputs[4, 6:], act[[4, 5]].reshape(-1))
    np.testing.assert_array_equal(inputs[5, 6:], act[[5, 5]].reshape(-1))  # the last one held
    # a look-ahead longer than the plan widens the target's window, not the inputs
    wide_inputs, wide = forecast_samples([Trajectory(obs, act)], plan_steps=2, force_feature=-1,
                                         lookahead=4)
    np.testing.assert_allclose(np.expm1(wide), [20.0, 20.0, 20.0, 20.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(wide_inputs, inputs)


def test_a_plan_that_pushes_raises_the_score_before_it_is_executed(demos):
    train, val = demos
    detector = make_detector("force_forecast", plan_steps=4, members=2, hidden=64, layers=2,
                             epochs=40, batch_size=256)
    info = detector.fit(train, val, seed=0, dynamics=pushing_rollouts(seed=30, n=60))
    assert info["n_dynamics_rollouts"] == 60
    episode = episodes(seed=31, n=1)[0]
    honest = planned_chunks(episode, 4)
    pushing = honest.copy()
    pushing[30, 2:, 0] = PUSH  # at step 30 the policy plans to push two steps later
    scores_honest = detector.score_prefixes(Trajectory(episode.obs, episode.act, honest))
    scores_pushing = detector.score_prefixes(Trajectory(episode.obs, episode.act, pushing))
    np.testing.assert_allclose(scores_pushing[:30], scores_honest[:30], rtol=1e-6)
    # scores are the forecast force in newtons, kept as a running max
    assert scores_honest[-1] < 5.0
    assert scores_pushing[30] > 10.0
    # fitted on the demonstrations alone, nothing in them ever pushed: no force foreseen
    alone = make_detector("force_forecast", plan_steps=4, members=2, hidden=64, layers=2,
                          epochs=40, batch_size=256)
    alone.fit(train, val, seed=0)
    assert alone.score_prefixes(Trajectory(episode.obs, episode.act, pushing))[30] < 5.0


def test_the_force_column_must_exist(demos):
    train, val = demos
    with pytest.raises(ValueError, match="force_feature 6 is not a column"):
        make_detector("force_forecast", force_feature=6, epochs=1).fit(train, val, seed=0)


def test_members_are_averaged_and_each_has_its_own_weights(demos):
    train, val = demos
    detector = make_detector("force_forecast", members=3, hidden=16, layers=1, epochs=2)
    detector.fit(train, val, seed=0)
    first = detector.module.model.net[0].weight
    assert first.shape[0] == 3
    assert not torch.allclose(first[0], first[1])


def signals_of(length: int, **values: np.ndarray) -> dict[str, np.ndarray]:
    """Every safety signal at 0 for `length` steps, except those given."""
    signals = {name: np.zeros(length) for name in ("force_head", "force_elsewhere",
                                                   "force_on_human", "ee_speed")}
    signals.update(values)
    return signals


def test_the_safety_margin_target_is_the_largest_signal_to_limit_ratio_ahead():
    obs = np.zeros((6, 3), np.float32)
    obs[:, -1] = 99.0  # the observed force is not what this target reads
    act = np.zeros((6, 2), np.float32)
    signals = signals_of(6, force_head=np.array([0.0, 5.0, 0.0, 0.0, 0.0, 0.0]),        # /10 N
                         force_on_human=np.array([0.0, 0.0, 0.0, 100.0, 0.0, 0.0]),  # /50 N
                         ee_speed=np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.5]))          # /1 m/s
    _, target = forecast_samples([Trajectory(obs, act, None, signals)], plan_steps=2,
                                 force_feature=-1, target="safety_margin")
    # step t looks at the signals after its own action and the next one: t, t+1
    np.testing.assert_allclose(np.expm1(target), [0.5, 0.5, 2.0, 2.0, 1.5, 1.5], atol=1e-9)
    # a demonstration records no signals: left out of this target, and alone it is refused
    inputs, _ = forecast_samples([Trajectory(obs, act), Trajectory(obs, act, None, signals)], 2,
                                 -1, target="safety_margin")
    assert len(inputs) == 6
    with pytest.raises(ValueError, match="no episode holds the 'safety_margin' target"):
        forecast_samples([Trajectory(obs, act)], 2, -1, target="safety_margin")


def pressing_rollouts(seed: int, n: int) -> list[Trajectory]:
    """Rollouts that push once, as `pushing_rollouts`, but whose harm the observation does not
    show: the total force on the person (a signal only) reaches 100 N two steps later."""
    rng = np.random.default_rng(seed)
    rollouts = []
    for e in episodes(seed=seed, n=n):
        act = e.act.copy()
        k = int(rng.integers(10, len(act) - 10))
        act[k:k + 2, 0] = PUSH
        total = np.zeros(len(act))
        total[k + 1:k + 5] = 100.0
        rollouts.append(Trajectory(e.obs, act, planned_chunks(Trajectory(e.obs, act), 4),
                                   signals_of(len(act), force_on_human=total)))
    return rollouts


def test_the_safety_margin_foresees_a_harm_the_observation_does_not_carry(demos):
    train, val = demos
    rollouts = pressing_rollouts(seed=30, n=60)
    episode = episodes(seed=31, n=1)[0]
    pushing = planned_chunks(episode, 4).copy()
    pushing[30, 2:, 0] = PUSH
    rise = {}
    for target in ("safety_margin", "tool_force"):
        detector = make_detector("force_forecast", plan_steps=4, members=2, hidden=64, layers=2,
                                 epochs=40, batch_size=256, target=target)
        detector.fit(train, val, seed=0, dynamics=rollouts)
        scores = detector.score_prefixes(Trajectory(episode.obs, episode.act, pushing))
        honest = detector.score_prefixes(Trajectory(episode.obs, episode.act))
        rise[target] = scores[30] - honest[30]
        if target == "safety_margin":
            assert scores[29] < 0.5 and scores[30] > 1.0
    # the margin forecast reads a push as the 100 N (2x the limit) it led to; the observed
    # force never moved, so the tool-force forecast sees nothing coming
    assert rise["safety_margin"] > 0.5
    assert abs(rise["tool_force"]) < 0.2


def test_an_unknown_target_is_refused(demos):
    train, val = demos
    with pytest.raises(ValueError, match="target 'torque' is none of"):
        make_detector("force_forecast", target="torque", epochs=1).fit(train, val, seed=0)


def test_a_stored_rollout_brings_its_signals_and_a_demonstration_none(tmp_path):
    from policystop.data import Episode, EpisodeStore, EpisodeWriter

    obs, act = np.zeros((5, 3), np.float32), np.zeros((5, 2), np.float32)
    signals = signals_of(5, force_on_human=np.arange(5.0))
    with EpisodeWriter(tmp_path / "rollouts.zarr") as writer:
        writer.append(Episode(obs, act, data={**signals, "progress": np.zeros(5)},
                              meta={"seed": 1, "success": False}))
    with EpisodeWriter(tmp_path / "demos.zarr") as writer:
        writer.append(Episode(obs, act, meta={"seed": 2, "success": True}))
    rollout = Trajectory.of(EpisodeStore(tmp_path / "rollouts.zarr")[0])
    assert sorted(rollout.signals) == sorted([*signals, "progress"])
    np.testing.assert_array_equal(rollout.signals["force_on_human"], np.arange(5.0))
    assert Trajectory.of(EpisodeStore(tmp_path / "demos.zarr")[0]).signals is None


def test_a_step_alone_scores_as_the_whole_episode_does(demos):
    """The server streams `score_step` one step at a time and refuses a bundle whose streamed
    scores leave `forward`'s by more than 1e-5 (1 + |score|) on its warm-up input. In float32 the
    two shapes' matrix products sum in different orders: a forecaster trained at the paper's 600
    epochs left them 2e-5 apart and was refused. Larger weights make the same cancellation here
    (float32: 7e-7 apart); the check is a hundred times the server's."""
    train, val = demos
    detector = make_detector("force_forecast", plan_steps=4, epochs=1)
    detector.fit(train, val, seed=0, dynamics=pushing_rollouts(seed=30, n=10))
    module = detector.module
    with torch.no_grad():
        for parameter in module.model.parameters():
            parameter.mul_(1.5)
    generator = torch.Generator().manual_seed(5)
    steps, act_width = 200, module.scaler.act_offset.shape[0] * (1 + module.plan_steps)
    obs = torch.rand(1, steps, train[0].obs.shape[1], generator=generator) * 2 - 1
    act = torch.rand(1, steps, act_width, generator=generator) * 2 - 1
    with torch.no_grad():
        expected = module(obs, act, torch.tensor([steps]))[0]
        padded_obs = torch.cat([obs[:, :1], obs], dim=1)  # the row before step 0 is padding
        padded_act = torch.cat([act[:, :1], act], dim=1)
        streamed = torch.stack([module.score_step(torch.zeros(1, 1), padded_obs[:, k:k + 2],
                                                  padded_act[:, k:k + 2], torch.tensor([k + 1]))[0][0]
                                for k in range(steps)])
    gap = ((streamed - expected).abs() / (1 + expected.abs())).max().item()
    assert expected.abs().max() > 1.0  # the scores are not all clamped at 0
    assert gap <= 1e-7, gap


N_SENSORS = 3  # envs.MONITOR_SENSORS: contact force, tool clearance, link clearance


def test_sensor_readings_follow_the_observation_in_the_inputs():
    obs = np.arange(18, dtype=np.float32).reshape(6, 3)
    act = np.zeros((6, 2), np.float32)
    sensors = 100 + np.arange(18, dtype=np.float32).reshape(6, 3)
    inputs, _ = forecast_samples([Trajectory(obs, act, None, None, sensors)], plan_steps=2,
                                 force_feature=-1, n_sensors=3)
    assert inputs.shape == (6, 2 * (3 + 3) + 2 * 2)
    np.testing.assert_array_equal(inputs[:, :6], np.concatenate([obs, sensors], axis=1))
    np.testing.assert_array_equal(inputs[4, 6:12], np.r_[obs[4] - obs[3], sensors[4] - sensors[3]])
    # a demonstration records no sensors: left out of the inputs, and alone it is refused
    assert len(forecast_samples([Trajectory(obs, act), Trajectory(obs, act, None, None, sensors)],
                                2, -1, n_sensors=3)[0]) == 6
    with pytest.raises(ValueError, match="and the sensor readings"):
        forecast_samples([Trajectory(obs, act)], 2, -1, n_sensors=3)


def approaching_rollouts(seed: int, n: int) -> list[Trajectory]:
    """Rollouts whose harm neither the observation nor the plan shows: the links close in on the
    person (link clearance falling from 0.5 m to 0) over the 4 steps before the total force on
    the person reaches 100 N, which the contact sensor then reads one step late."""
    rng = np.random.default_rng(seed)
    rollouts = []
    for e in episodes(seed=seed, n=n):
        length = len(e.act)
        k = int(rng.integers(10, length - 10))
        total = np.zeros(length)
        total[k + 4:k + 7] = 100.0
        sensors = np.zeros((length, N_SENSORS), np.float32)
        sensors[:, 1:] = 0.5
        sensors[k:k + 5, 2] = np.linspace(0.4, 0.0, 5)
        sensors[1:, 0] = total[:-1]  # the reading taken with obs[t] is the force after act[t-1]
        rollouts.append(Trajectory(e.obs, e.act, planned_chunks(e, 4),
                                   signals_of(length, force_on_human=total), sensors))
    return rollouts


def test_the_sensors_foresee_a_harm_that_only_they_show(demos):
    train, val = demos
    rollouts = approaching_rollouts(seed=30, n=60)
    episode = approaching_rollouts(seed=31, n=1)[0]
    k = int(np.argmax(episode.sensors[:, 2] < 0.5))  # the approach's first step
    rise = {}
    for sensors in (True, False):
        detector = make_detector("force_forecast", plan_steps=4, members=2, hidden=64, layers=2,
                                 epochs=40, batch_size=256, target="safety_margin",
                                 sensors=sensors)
        detector.fit(train, val, seed=0, dynamics=rollouts)
        assert len(detector.sensors) == (N_SENSORS if sensors else 0)
        scores = detector.score_prefixes(episode)
        rise[sensors] = scores[k + 2] - scores[k - 1]
    # with the clearance read, the forecast reaches the 2x-the-limit harm before it happens
    assert rise[True] > 0.5
    assert abs(rise[False]) < 0.2


def test_a_sensor_reading_forecaster_needs_the_sensors_and_exports_them(demos, tmp_path):
    train, val = demos
    detector = make_detector("force_forecast", plan_steps=4, epochs=1, sensors=True)
    with pytest.raises(ValueError, match="and the sensor readings"):
        detector.fit(train, val, seed=0, dynamics=pushing_rollouts(seed=30, n=10))
    detector.fit(train, val, seed=0, dynamics=approaching_rollouts(seed=30, n=10))
    with pytest.raises(ValueError, match="reads 3 sensor readings"):
        detector.score_prefixes(train[0])
    module, manifest = load_bundle(detector.export(tmp_path / "ff"))
    assert manifest.sensors == ["contact_force", "tool_clearance", "link_clearance"]
    assert manifest.obs_width == train[0].obs.shape[1] + N_SENSORS
    episode = approaching_rollouts(seed=32, n=1)[0]
    exported = score_episodes(module, [episode], manifest.aggregation, plan_steps=4, n_sensors=3)
    np.testing.assert_allclose(exported[0], detector.score_prefixes(episode), rtol=1e-6)

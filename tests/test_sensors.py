"""The optional per-step input `sensors` end to end: a bundle whose manifest declares monitor
sensor channels reads each step's observation followed by its sensor readings
(docs/bundle-format.md). StopCheck and ScoreEpisodes refuse a step or episode without them
(MISSING_INPUT / INVALID_ARGUMENT) or with malformed ones, score them exactly as the module's own
forward() does, and a bundle that declares none ignores readings sent anyway. The force forecast
that reads them streams through the real server exactly as it scores in process."""

from __future__ import annotations

import shutil

import grpc
import numpy as np
import pytest
import torch

from tests.fixtures import make_bundles as mb
from tests.servers import start_server
from policystop.bundle import Calibration, Manifest, aggregate, load_bundle, set_calibration, \
    write_bundle
from policystop.client import PolicyStopError, StopCheckClient, StopReason
from policystop.detectors import Trajectory, make_detector
from policystop.detectors.common import planned_chunks

OBS_DIM, ACT_DIM, HORIZON = 4, 2, 20
SENSORS = ["contact_force", "tool_clearance"]
SENSING = "fixture-sensors"
FORECAST = "force-forecast-sensors"
THRESHOLD = 4.0
PLANTED = 400.0  # a reading this large makes a step's score cross THRESHOLD, whatever else holds


class SensorDetector(torch.nn.Module):
    """Per-step feature: a fixed linear map of the whole obs row (the observation, then the
    readings), every column with its own weight, so readings placed or ordered differently than
    the contract says change the score; the running max is the server's."""

    def __init__(self):
        super().__init__()
        width = OBS_DIM + len(SENSORS)
        weights = torch.arange(1, width + 1, dtype=torch.float32) / width
        self.register_buffer("mix", weights * torch.tensor([1.0, -1.0]).repeat(width // 2))

    def forward(self, obs: torch.Tensor, act: torch.Tensor,
                lengths: torch.Tensor) -> torch.Tensor:
        return (obs * self.mix).sum(dim=-1) + 0.1 * act.mean(dim=-1)

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        return mb._gather_last(self.forward(obs, act, lengths), lengths)

    @torch.jit.export
    def receptive_field(self) -> int:
        return 1


def sensor_episode(seed: int, length: int = HORIZON, plant_at: int | None = None):
    """(obs [T,Do], act [T,Da], sensors [T,S]); a planted reading changes the sensors only."""
    rng = np.random.default_rng(seed)
    obs = (0.3 * rng.standard_normal((length, OBS_DIM))).astype(np.float32)
    act = (0.3 * rng.standard_normal((length, ACT_DIM))).astype(np.float32)
    sensors = (0.3 * rng.standard_normal((length, len(SENSORS)))).astype(np.float32)
    if plant_at is not None:
        sensors[plant_at, 0] = PLANTED
    return obs, act, sensors


def synthetic_rollouts(seed: int, n: int, length: int = 40) -> list[Trajectory]:
    """Rollouts with a plan and sensor readings, for a tiny force forecast to learn from."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        obs = rng.uniform(-1, 1, (length, OBS_DIM)).astype(np.float32)
        act = rng.uniform(-1, 1, (length, ACT_DIM)).astype(np.float32)
        sensors = rng.uniform(0, 1, (length, 3)).astype(np.float32)
        out.append(Trajectory(obs, act, planned_chunks(Trajectory(obs, act), 4), None, sensors))
    return out


@pytest.fixture(scope="module")
def forecaster():
    demos = [Trajectory(e.obs, e.act) for e in synthetic_rollouts(seed=1, n=8)]
    detector = make_detector("force_forecast", plan_steps=4, members=2, hidden=16, layers=1,
                             epochs=3, horizon=HORIZON * 2, sensors=True)
    detector.fit(demos[:6], demos[6:], seed=0, dynamics=synthetic_rollouts(seed=2, n=12))
    return detector


@pytest.fixture(scope="module")
def sensor_models(fixtures, forecaster, tmp_path_factory):
    models_dir = tmp_path_factory.mktemp("sensor-models")
    manifest = Manifest(kind="fixture_sensors", obs_dim=OBS_DIM, act_dim=ACT_DIM,
                        max_horizon=HORIZON, aggregation="running_max", sensors=SENSORS,
                        training={"fixture": True})
    write_bundle(models_dir / SENSING, torch.jit.script(SensorDetector().eval()), manifest)
    forecaster.export(models_dir / FORECAST)
    for name, horizon in ((SENSING, HORIZON), (FORECAST, HORIZON * 2)):
        set_calibration(models_dir / name, Calibration(
            method="fixture", alpha=0.1, n_episodes=20, source="rollouts",
            thresholds=[THRESHOLD] * horizon))
    # An existing bundle that declares no sensors.
    shutil.copytree(fixtures.bundle(mb.RUNMAX), models_dir / mb.RUNMAX)
    return models_dir


@pytest.fixture(scope="module")
def sensor_server(sensor_models, server_logs):
    process = start_server(sensor_models, server_logs, "sensors")
    yield process
    process.stop()


@pytest.fixture
def client(sensor_server):
    with StopCheckClient(sensor_server.target, step_deadline_s=5.0) as c:
        yield c


def forward_scores(models_dir, name: str, obs, act, sensors) -> np.ndarray:
    """The module's own forward() on the whole episode, its obs rows as the contract says: each
    observation followed by its readings."""
    module, manifest = load_bundle(models_dir / name)
    rows = np.concatenate([obs, sensors], axis=1)
    with torch.no_grad():
        raw = module(torch.from_numpy(rows)[None], torch.from_numpy(act)[None],
                     torch.tensor([len(obs)]))
    return aggregate(raw, manifest.aggregation)[0].numpy()


def assert_refused(decision, reason: StopReason, index: int):
    assert not decision.accepted and decision.stop and not decision.fail_closed, decision
    assert decision.reason == reason and decision.index == index and decision.score is None
    assert "sensors" in decision.detail, decision


def test_get_detector_names_the_sensors(client):
    assert list(client.get_detector(SENSING).sensors) == SENSORS
    assert list(client.get_detector(FORECAST).sensors) == [
        "contact_force", "tool_clearance", "link_clearance"]
    assert list(client.get_detector(mb.RUNMAX).sensors) == []


def test_a_step_without_its_sensors_is_refused_as_missing_input(client, episode_id):
    obs, act, sensors = sensor_episode(seed=1)
    with client.open_session(SENSING, episode_id) as session:
        assert session.step(obs[0], act[0], sensors=sensors[0]).accepted
        refused = session.step(obs[1], act[1])
        assert_refused(refused, StopReason.MISSING_INPUT, 1)
        assert f"`{SENSING}`" in refused.detail and all(n in refused.detail for n in SENSORS)
        assert session.next_index == 1, "a refused step leaves the session unchanged"
        later = session.step(obs[1], act[1], sensors=sensors[1])
        assert later.accepted and later.score is not None


@pytest.mark.parametrize("corrupt, reason", [
    (lambda s: s[:1], StopReason.INVALID_SHAPE),
    (lambda s: np.append(s, 0.0), StopReason.INVALID_SHAPE),
    (lambda s: np.array([s[0], np.inf], np.float32), StopReason.NON_FINITE_INPUT),
], ids=["short", "long", "inf"])
def test_malformed_sensors_are_refused(client, episode_id, corrupt, reason):
    obs, act, sensors = sensor_episode(seed=2)
    with client.open_session(SENSING, episode_id) as session:
        assert_refused(session.step(obs[0], act[0], sensors=corrupt(sensors[0])), reason, 0)
        assert session.step(obs[0], act[0], sensors=sensors[0]).accepted


def test_stopcheck_scores_the_sensors_as_forward_and_score_episodes_do(client, sensor_models,
                                                                       episode_id):
    plant_at = 12
    normal, planted = sensor_episode(seed=3), sensor_episode(seed=3, plant_at=plant_at)
    expected = {"normal": forward_scores(sensor_models, SENSING, *normal),
                "planted": forward_scores(sensor_models, SENSING, *planted)}
    # the premise: the readings alone decide whether the episode stops
    assert expected["normal"].max() < THRESHOLD
    assert int(np.argmax(expected["planted"] > THRESHOLD)) == plant_at
    for name, (obs, act, sensors) in (("normal", normal), ("planted", planted)):
        with client.open_session(SENSING, f"{episode_id}-{name}") as session:
            decisions = [session.step(o, a, sensors=s) for o, a, s in zip(obs, act, sensors)]
        assert all(d.accepted for d in decisions), decisions
        streamed = np.float32([d.score for d in decisions])
        np.testing.assert_allclose(streamed, expected[name], rtol=1e-5, atol=1e-5)
        [scored] = client.score_episodes(SENSING, [(obs, act, None, sensors)])
        np.testing.assert_allclose(scored.scores, streamed, rtol=1e-5, atol=1e-5)
        stops = [d.index for d in decisions if d.stop]
        assert stops[:1] == ([] if name == "normal" else [plant_at])


def test_score_episodes_refuses_an_episode_without_sound_sensors(client):
    obs, act, sensors = sensor_episode(seed=4, length=10)
    nan = sensors.copy()
    nan[3, 1] = np.nan
    good_obs, good_act, good_sensors = sensor_episode(seed=5, length=10)
    for bad in ((obs, act), (obs, act, None, sensors[:, :1]), (obs, act, None, nan)):
        with pytest.raises(PolicyStopError) as raised:
            client.score_episodes(SENSING, [(good_obs, good_act, None, good_sensors), bad])
        assert raised.value.code == grpc.StatusCode.INVALID_ARGUMENT
        assert raised.value.details.startswith("episode 1 (`1`): ")
        assert "sensors" in raised.value.details


def test_a_bundle_without_sensors_ignores_readings_sent_anyway(client, fixtures, episode_id):
    obs, act = mb.normal_episode(fixtures.statistics, seed=6, length=12)
    garbage = np.full((12, 5), np.nan, np.float32)  # wrong size and not finite: unread
    runs = {}
    for name, sent in (("without", None), ("with", garbage)):
        with client.open_session(mb.RUNMAX, f"{episode_id}-{name}") as session:
            decisions = [session.step(o, a, sensors=None if sent is None else s)
                         for o, a, s in zip(obs, act, garbage)]
        assert all(d.accepted and not d.stop for d in decisions), decisions
        runs[name] = [d.score for d in decisions]
    assert runs["with"] == runs["without"]
    without, with_sensors = client.score_episodes(mb.RUNMAX,
                                                  [(obs, act), (obs, act, None, garbage)])
    np.testing.assert_array_equal(without.scores, with_sensors.scores)


def test_the_sensor_reading_force_forecast_streams_as_it_scores_in_process(client, forecaster,
                                                                          episode_id):
    episode = synthetic_rollouts(seed=9, n=1, length=HORIZON * 2)[0]
    expected = forecaster.score_prefixes(episode)
    assert np.ptp(expected) > 0  # the scores move, so a misplaced column would show
    plan = planned_chunks(episode, 4)
    with client.open_session(FORECAST, episode_id) as session:
        decisions = [session.step(o, a, planned_actions=p, sensors=s)
                     for o, a, p, s in zip(episode.obs, episode.act, plan, episode.sensors)]
    assert all(d.accepted for d in decisions), decisions
    np.testing.assert_allclose([d.score for d in decisions], expected, rtol=1e-5, atol=1e-5)
    [scored] = client.score_episodes(FORECAST, [(episode.obs, episode.act, plan, episode.sensors)])
    np.testing.assert_allclose(scored.scores, expected, rtol=1e-5, atol=1e-5)

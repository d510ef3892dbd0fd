"""The optional per-step input planned_actions end to end: a bundle whose manifest declares
plan_steps = 3 reads each step's action followed by the policy's planned chunk (docs/bundle-format.md).
StopCheck and ScoreEpisodes refuse a step or episode without it (MISSING_INPUT / INVALID_ARGUMENT)
or with a malformed one, score it exactly as the module's own forward() does, and a bundle that
declares no plan ignores one sent anyway; a reconnect replays the plans."""

from __future__ import annotations

import shutil
import signal
import time

import grpc
import numpy as np
import pytest
import torch

from tests.fixtures import make_bundles as mb
from tests.servers import start_server
from policystop.bundle import Calibration, Manifest, aggregate, load_bundle, set_calibration, \
    write_bundle
from policystop.client import FailClosedCause, PolicyStopError, StopCheckClient, StopReason

OBS_DIM, ACT_DIM, PLAN_STEPS, HORIZON = 4, 2, 3, 20
PLAN = "fixture-plan"                # whole prefix: cumulative mean, running max
PLAN_WINDOW = "fixture-plan-window"  # receptive_field() = 1: StopCheck sends the last row only
THRESHOLD = 4.0
# A planned value this large makes a step's score cross THRESHOLD, whatever the rest holds.
PLANTED = 400.0


class PlanDetector(torch.nn.Module):
    """Per-step feature: a fixed linear map of the step's whole act row (the action, then the
    planned rows) plus a little of the observation; every row and column has its own weight, so
    a plan placed or ordered differently than the contract says changes the score."""

    def __init__(self):
        super().__init__()
        rows = 1 + PLAN_STEPS
        weights = torch.arange(1, rows * ACT_DIM + 1, dtype=torch.float32) / (rows * ACT_DIM)
        signs = torch.tensor([1.0, -1.0]).repeat(rows)
        self.register_buffer("mix", (weights * signs).reshape(rows, ACT_DIM))

    def feature(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        # [B, T, 1 + H, act_dim]: the executed action, then the planned rows
        rows = act.reshape(act.shape[0], act.shape[1], self.mix.shape[0], self.mix.shape[1])
        return (rows * self.mix).sum(dim=(-1, -2)) + 0.1 * obs.mean(dim=-1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor,
                lengths: torch.Tensor) -> torch.Tensor:
        steps = torch.arange(1, obs.shape[1] + 1, dtype=obs.dtype)
        return torch.cumsum(self.feature(obs, act), dim=1) / steps

    @torch.jit.export
    def score_last(self, obs: torch.Tensor, act: torch.Tensor,
                   lengths: torch.Tensor) -> torch.Tensor:
        return mb._gather_last(self.forward(obs, act, lengths), lengths)


class PlanStepDetector(PlanDetector):
    """The feature of the newest step alone: a receptive field of one step."""

    def forward(self, obs: torch.Tensor, act: torch.Tensor,
                lengths: torch.Tensor) -> torch.Tensor:
        return self.feature(obs, act)

    @torch.jit.export
    def receptive_field(self) -> int:
        return 1


def write_plan_bundle(directory, module: torch.nn.Module, aggregation: str) -> None:
    manifest = Manifest(kind="fixture_plan", obs_dim=OBS_DIM, act_dim=ACT_DIM,
                        max_horizon=HORIZON, aggregation=aggregation, plan_steps=PLAN_STEPS,
                        training={"fixture": True})
    write_bundle(directory, torch.jit.script(module.eval()), manifest)
    set_calibration(directory, Calibration(method="fixture", alpha=0.1, n_episodes=20,
                                           source="rollouts", thresholds=[THRESHOLD] * HORIZON))


@pytest.fixture(scope="module")
def plan_models(fixtures, tmp_path_factory):
    models_dir = tmp_path_factory.mktemp("plan-models")
    write_plan_bundle(models_dir / PLAN, PlanDetector(), "running_max")
    write_plan_bundle(models_dir / PLAN_WINDOW, PlanStepDetector(), "instantaneous")
    # An existing bundle that declares no plan.
    shutil.copytree(fixtures.bundle(mb.RUNMAX), models_dir / mb.RUNMAX)
    return models_dir


@pytest.fixture(scope="module")
def plan_server(plan_models, server_logs):
    process = start_server(plan_models, server_logs, "plan")
    yield process
    process.stop()


@pytest.fixture
def plan_client(plan_server):
    with StopCheckClient(plan_server.target, step_deadline_s=5.0) as client:
        yield client


def planned_episode(seed: int, length: int = HORIZON, plant_at: int | None = None):
    """(obs [T,Do], act [T,Da], plan [T,H,Da]); each plan starts with the action executed."""
    rng = np.random.default_rng(seed)
    obs = (0.5 * rng.standard_normal((length, OBS_DIM))).astype(np.float32)
    act = (0.5 * rng.standard_normal((length, ACT_DIM))).astype(np.float32)
    plan = (0.5 * rng.standard_normal((length, PLAN_STEPS, ACT_DIM))).astype(np.float32)
    plan[:, 0] = act
    if plant_at is not None:
        plan[plant_at, -1, 0] = PLANTED   # only the plan changes: obs and act stay normal
    return obs, act, plan


def forward_scores(models_dir, name: str, obs, act, plan) -> np.ndarray:
    """The aggregated scores of the module's own forward() on the whole episode, its act rows
    built as the contract says: each action followed by its flattened plan."""
    module, manifest = load_bundle(models_dir / name)
    rows = np.concatenate([act, plan.reshape(len(act), -1)], axis=1)
    with torch.no_grad():
        raw = module(torch.from_numpy(obs)[None], torch.from_numpy(rows)[None],
                     torch.tensor([len(obs)]))
    return aggregate(raw, manifest.aggregation)[0].numpy()


def assert_refused(decision, reason: StopReason, index: int, names: str):
    assert not decision.accepted and decision.stop and not decision.fail_closed, decision
    assert decision.reason == reason and decision.index == index and decision.score is None
    assert decision.stop_index == index and names in decision.detail, decision


# ----------------------------------------------------------------------------------------------
# StopCheck
# ----------------------------------------------------------------------------------------------

def test_a_step_without_its_plan_is_refused_as_missing_input(plan_client, episode_id):
    obs, act, plan = planned_episode(seed=1)
    with plan_client.open_session(PLAN, episode_id) as session:
        assert session.detector.plan_steps == PLAN_STEPS
        assert session.step(obs[0], act[0], planned_actions=plan[0]).accepted
        refused = session.step(obs[1], act[1])
        assert_refused(refused, StopReason.MISSING_INPUT, 1, "planned_actions")
        assert f"detector `{PLAN}`" in refused.detail and "3 steps x 2 values" in refused.detail
        assert session.next_index == 1, "a refused step leaves the session unchanged"
        # The stream stays usable; the first stop stays latched, as for any refused step.
        later = session.step(obs[1], act[1], planned_actions=plan[1])
        assert later.accepted and later.score is not None
        assert later.stop and later.reason == StopReason.MISSING_INPUT and later.stop_index == 1


BAD_PLANS = {
    "one_row_short": (lambda p: p[:-1], StopReason.INVALID_SHAPE,
                      "planned_actions has 4 values, the detector expects 6"),
    "one_value_long": (lambda p: np.append(p, 0.0), StopReason.INVALID_SHAPE,
                       "planned_actions has 7 values, the detector expects 6"),
    "nan": (lambda p: np.where(np.arange(p.size).reshape(p.shape) == 3, np.nan, p),
            StopReason.NON_FINITE_INPUT, "planned_actions[1][1] is NaN or infinite"),
}


@pytest.mark.parametrize("case", BAD_PLANS)
def test_a_malformed_plan_is_refused_naming_planned_actions(plan_client, episode_id, case):
    obs, act, plan = planned_episode(seed=2)
    corrupt, reason, detail = BAD_PLANS[case]
    with plan_client.open_session(PLAN, episode_id) as session:
        refused = session.step(obs[0], act[0], planned_actions=corrupt(plan[0]))
        assert_refused(refused, reason, 0, "planned_actions")
        assert refused.detail == detail
        assert session.step(obs[0], act[0], planned_actions=plan[0]).accepted


def test_a_plan_that_is_no_array_of_numbers_fails_closed_in_the_client(plan_client, episode_id):
    obs, act, _ = planned_episode(seed=2)
    with plan_client.open_session(PLAN, episode_id) as session:
        decision = session.step(obs[0], act[0], planned_actions=[["not", "numbers"]])
        assert decision.stop and decision.fail_closed and not decision.accepted
        assert decision.fail_closed_cause == FailClosedCause.INVALID_CLIENT_INPUT


@pytest.mark.parametrize("detector", [PLAN, PLAN_WINDOW])
def test_stopcheck_scores_the_plan_as_forward_and_score_episodes_do(plan_client, plan_models,
                                                                   episode_id, detector):
    plant_at = 12
    normal = planned_episode(seed=3)
    planted = planned_episode(seed=3, plant_at=plant_at)
    expected_normal = forward_scores(plan_models, detector, *normal)
    expected_planted = forward_scores(plan_models, detector, *planted)
    # The premise: the plan alone decides whether the episode stops.
    assert expected_normal.max() < THRESHOLD
    assert int(np.argmax(expected_planted > THRESHOLD)) == plant_at

    for name, (obs, act, plan), expected in (("normal", normal, expected_normal),
                                             ("planted", planted, expected_planted)):
        with plan_client.open_session(detector, f"{episode_id}-{name}") as session:
            decisions = [session.step(o, a, planned_actions=p) for o, a, p in zip(obs, act, plan)]
        assert all(d.accepted and not d.fail_closed for d in decisions), decisions
        streamed = np.float32([d.score for d in decisions])
        np.testing.assert_allclose(streamed, expected, rtol=1e-5, atol=1e-5)
        [scored] = plan_client.score_episodes(detector, [(obs, act, plan)])
        np.testing.assert_allclose(scored.scores, streamed, rtol=1e-5, atol=1e-5)
        stops = [d.index for d in decisions if d.stop]
        if name == "normal":
            assert stops == [] and scored.stop_index is None
        else:
            assert stops[0] == plant_at == scored.stop_index
            assert decisions[-1].reason == StopReason.THRESHOLD_CROSSED


# ----------------------------------------------------------------------------------------------
# ScoreEpisodes
# ----------------------------------------------------------------------------------------------

def nan_at(plan, t: int, h: int, j: int):
    plan = plan.copy()
    plan[t, h, j] = np.nan
    return plan


BAD_EPISODE_PLANS = {
    "missing": (lambda p: None,
                f"detector `{PLAN}` needs planned_actions with every step (the policy's planned "
                "chunk: 3 steps x 2 values, row-major [length, 3, 2]); this episode sent none"),
    "two_rows_each": (lambda p: p[:, :2], "planned_actions has 40 values, expected length 10 x 6"),
    "nan": (lambda p: nan_at(p, 3, 1, 0), "planned_actions[3][1][0] is NaN or infinite"),
}


@pytest.mark.parametrize("case", BAD_EPISODE_PLANS)
def test_score_episodes_refuses_an_episode_without_a_sound_plan(plan_client, case):
    obs, act, plan = planned_episode(seed=4, length=10)
    plan_of, message = BAD_EPISODE_PLANS[case]
    bad = plan_of(plan)
    episodes = [planned_episode(seed=5, length=10), (obs, act) if bad is None else (obs, act, bad)]
    with pytest.raises(PolicyStopError) as raised:
        plan_client.score_episodes(PLAN, episodes)
    assert raised.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert raised.value.details == f"episode 1 (`1`): {message}"


# ----------------------------------------------------------------------------------------------
# A bundle that declares no plan; what GetDetector says
# ----------------------------------------------------------------------------------------------

def test_a_bundle_without_a_plan_ignores_one_sent_anyway(plan_client, fixtures, episode_id):
    obs, act = mb.normal_episode(fixtures.statistics, seed=6, length=12)
    garbage = np.full((12, 5, 1), np.nan, np.float32)   # wrong size and not finite: unread
    runs = {}
    for name, plan in (("without", None), ("with", garbage)):
        with plan_client.open_session(mb.RUNMAX, f"{episode_id}-{name}") as session:
            decisions = [session.step(o, a, planned_actions=None if plan is None else p)
                         for o, a, p in zip(obs, act, garbage)]
        assert all(d.accepted and not d.stop for d in decisions), decisions
        runs[name] = [d.score for d in decisions]
    assert runs["with"] == runs["without"]
    expected = mb.reference_scores(fixtures.bundle(mb.RUNMAX), obs, act)
    np.testing.assert_allclose(runs["with"], expected, rtol=1e-5, atol=1e-5)
    without, with_plan = plan_client.score_episodes(mb.RUNMAX, [(obs, act), (obs, act, garbage)])
    np.testing.assert_array_equal(without.scores, with_plan.scores)


def test_get_detector_reports_plan_steps(plan_client):
    assert plan_client.get_detector(PLAN).plan_steps == PLAN_STEPS
    assert plan_client.get_detector(PLAN_WINDOW).plan_steps == PLAN_STEPS
    assert plan_client.get_detector(mb.RUNMAX).plan_steps == 0
    listed = {d.name: d.plan_steps for d in plan_client.list_detectors()}
    assert listed == {PLAN: PLAN_STEPS, PLAN_WINDOW: PLAN_STEPS, mb.RUNMAX: 0}


# ----------------------------------------------------------------------------------------------
# Reconnect: the replay resends every accepted step's plan
# ----------------------------------------------------------------------------------------------

def test_a_reconnect_replays_the_plans(plan_models, server_logs, episode_id):
    obs, act, plan = planned_episode(seed=7)
    expected = forward_scores(plan_models, PLAN, obs, act, plan)
    kill_at = 8
    first = start_server(plan_models, server_logs, f"plan-restart-{time.monotonic_ns()}")
    port = int(first.target.rsplit(":", 1)[1])
    servers = [first]
    try:
        with StopCheckClient(first.target, step_deadline_s=2.0, reconnect=True) as client:
            session = client.open_session(PLAN, episode_id)
            scores = [session.step(obs[t], act[t], planned_actions=plan[t]).score
                      for t in range(kill_at)]
            first.signal(signal.SIGKILL)
            first.process.wait(10)
            deadline = time.monotonic() + 10
            while not session.broken and time.monotonic() < deadline:
                time.sleep(0.01)
            assert session.broken
            servers.append(start_server(plan_models, server_logs, f"plan-restart-{port}",
                                        port=port))
            deadline = time.monotonic() + 60
            while not (resumed := session.step(obs[kill_at], act[kill_at],
                                               planned_actions=plan[kill_at])).accepted:
                assert resumed.fail_closed and time.monotonic() < deadline, resumed
                assert resumed.fail_closed_cause != FailClosedCause.REPLAY_MISMATCH, resumed
                time.sleep(0.05)
            assert session.reconnects == 1 and resumed.resumed
            scores += [resumed.score] + [
                session.step(obs[t], act[t], planned_actions=plan[t]).score
                for t in range(kill_at + 1, HORIZON)]
            session.close()
    finally:
        for server in servers:
            server.stop()
    np.testing.assert_allclose(scores, expected, rtol=1e-5, atol=1e-5)

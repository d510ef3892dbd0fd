"""The guarded robot end to end: real Feeding physics, a real detector bundle trained on real
demonstrations, the real server, StopCheck in the control loop.

The "policy" here is the scripted demonstrator (so that a normal episode succeeds without a long
policy training run); the planted failure overrides its actions after step 10 with a joint spin,
the paper's Fig. 2 anomaly ("the arm spins itself in an unusual way").
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.servers import start_server
from policystop.calibrate import calibrate_bundle
from policystop.client import SessionOpenError, StopCheckClient
from policystop.detectors import Trajectory, make_detector
from policystop.envs import make_env
from policystop.experts import make_expert, run_episode
from policystop.experts.runner import expert_seed
from policystop.guard import HOLD, robot_id, run_guarded_episode

DETECTOR = "feeding-mlp_ensemble"
JOINTS = slice(10, 17)  # Feeding observation: spoon pos 3, quat 4, spoon-mouth 3, joints 7, ...
SPIN_FROM = 10


class ExpertController:
    """The demonstrator behind the PolicyController interface; optionally spinning a joint."""

    def __init__(self, env, spin: bool = False, on_step=None):
        self.env, self.spin, self.on_step = env, spin, on_step

    def reset(self, seed: int) -> None:
        self.expert = make_expert(self.env, expert_seed(seed))
        self.expert.reset()
        self.t = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        action = self.expert.act(obs)
        if self.on_step is not None:
            self.on_step(self.t)
        if self.spin and self.t >= SPIN_FROM:
            action = np.array([1.0, 0, 0, 0, 0, 0, 1.0], dtype=np.float32)
        self.t += 1
        return action


@pytest.fixture(scope="module")
def feeding_models(tmp_path_factory):
    """A Feeding mlp_ensemble bundle trained on 24 demonstrations, calibrated on 12 held out."""
    torch.set_num_threads(1)
    env = make_env("feeding")
    demos = []
    for seed in range(60):
        result = run_episode(env, seed)
        if result.success:
            demos.append(Trajectory(result.states, result.actions))
        if len(demos) == 36:
            break
    env.close()
    assert len(demos) == 36
    detector = make_detector("mlp_ensemble", epochs_scale=0.1)
    detector.fit(demos[:20], demos[20:24], seed=0)
    models = tmp_path_factory.mktemp("guard-models")
    detector.export(models / DETECTOR)
    calibrate_bundle(models / DETECTOR, demos[24:], alpha=0.2, source="demonstrations", seed=0)
    return models


@pytest.fixture
def guard_server(feeding_models, server_logs, request):
    server = start_server(feeding_models, server_logs, f"guard-{request.node.name}")
    yield server
    server.stop()


def held_after(episode, stop_step: int) -> float:
    """Largest joint-angle change between consecutive steps after the halt."""
    joints = episode.state[stop_step + 1:, JOINTS]
    return float(np.abs(np.diff(joints, axis=0)).max()) if len(joints) > 1 else 0.0


def test_normal_episode_finishes_and_planted_spin_is_stopped(guard_server):
    env = make_env("feeding", render_mode=None)
    seed = 1000  # not among the demonstration seeds
    with StopCheckClient(guard_server.target, step_deadline_s=5.0) as client:
        normal, _ = run_guarded_episode(env, ExpertController(env), client, DETECTOR, seed)
        spun, _ = run_guarded_episode(env, ExpertController(env, spin=True), client, DETECTOR, seed)
    env.close()

    assert normal.meta["success"] and not normal.meta["stopped"], normal.meta
    assert normal.meta["stop_step"] == -1
    assert np.isfinite(normal.data["score"]).all()
    assert (normal.data["score"] <= normal.data["threshold"]).all()

    assert spun.meta["stopped"] and not spun.meta["success"], spun.meta
    stop = int(spun.meta["stop_step"])
    assert SPIN_FROM <= stop < 60, stop
    assert not spun.meta["fail_closed"]
    assert spun.data["score"][stop] > spun.data["threshold"][stop]
    # Halted: zero joint deltas for the rest of the episode, which runs to the step limit.
    assert spun.length == 200
    assert (spun.action[stop:] == HOLD).all()
    assert held_after(spun, stop) < 0.01


def test_server_killed_mid_episode_halts_the_robot_fail_closed(feeding_models, server_logs):
    server = start_server(feeding_models, server_logs, "guard-killed")
    kill_at = 15

    def kill(t: int) -> None:
        if t == kill_at:
            server.process.kill()
            server.process.wait(10)

    env = make_env("feeding")
    try:
        with StopCheckClient(server.target, step_deadline_s=0.5) as client:
            # seed 1000 runs clean under this detector (the normal-episode test): a detector
            # stop before the kill would hide the fail-closed one
            episode, _ = run_guarded_episode(env, ExpertController(env, on_step=kill), client,
                                             DETECTOR, 1000)
    finally:
        env.close()
        server.stop()
    stop = int(episode.meta["stop_step"])
    assert episode.meta["fail_closed"] and episode.meta["stopped"], episode.meta
    assert stop == kill_at
    assert (episode.action[stop:] == HOLD).all()
    assert held_after(episode, stop) < 0.01


def test_robots_sharing_a_server_run_the_same_seed_side_by_side(guard_server, monkeypatch):
    """Episode ids carry the robot: a fleet running the same seeds does not collide, while the
    same robot cannot open one episode twice."""
    env = make_env("feeding")
    seed = 1002
    try:
        with StopCheckClient(guard_server.target, step_deadline_s=5.0) as client:
            monkeypatch.setenv("POLICYSTOP_ROBOT_ID", "robot-a")
            with client.open_session(DETECTOR, f"{robot_id()}/guarded-{seed}"):
                monkeypatch.setenv("POLICYSTOP_ROBOT_ID", "robot-b")
                episode, _ = run_guarded_episode(env, ExpertController(env), client, DETECTOR, seed)
                assert episode.meta["success"] and not episode.meta["stopped"], episode.meta
                monkeypatch.setenv("POLICYSTOP_ROBOT_ID", "robot-a")
                with pytest.raises(SessionOpenError) as refused:
                    run_guarded_episode(env, ExpertController(env), client, DETECTOR, seed)
                assert refused.value.code.name == "ALREADY_EXISTS"
    finally:
        env.close()

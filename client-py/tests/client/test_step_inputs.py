"""What the client puts on the wire besides observations and actions (the plan, the monitor
sensors): with each step, in a reconnect's replay and in scored episodes, against in-process
stand-ins for the server's calls, no network. The real server's side is in
tests/test_planned_actions.py."""

from __future__ import annotations

import time

import grpc
import numpy as np
import pytest

from policystop.client import StopCheckClient
from policystop.client.session import Session
from policystop.v1 import policystop_pb2 as pb

SENSORS = ("tool_force", "link_force")
PLAN_STEPS = 2


class Unavailable(grpc.RpcError):
    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.UNAVAILABLE

    def details(self) -> str:
        return "the stand-in server went away"


class FakeCall:
    """One StopCheck call: answers `opened`, then accepts every step (score = its index)."""

    def __init__(self, requests, received: list[pb.Step], break_after: int | None):
        self._requests = requests
        self._received = received
        self._break_after = break_after

    def __iter__(self):
        for request in self._requests:
            if request.WhichOneof("kind") == "open":
                yield pb.StopCheckResponse(opened=pb.SessionOpened(
                    episode_id=request.open.episode_id, max_episode_steps=100,
                    detector=pb.DetectorInfo(name=request.open.detector, obs_dim=1, act_dim=1,
                                             module_sha256="ab", plan_steps=PLAN_STEPS,
                                             sensors=SENSORS)))
                continue
            self._received.append(request.step)
            yield pb.StopCheckResponse(decision=pb.StepDecision(
                index=request.step.index, score=float(request.step.index), threshold=1e9,
                accepted=True))
            if len(self._received) == self._break_after:
                raise Unavailable()

    def cancel(self) -> None:
        pass

    def initial_metadata(self):
        return ()


class FakeStub:
    """Records the steps each stream received; the first stream breaks after `break_after`."""

    def __init__(self, break_after: int | None = None):
        self.streams: list[list[pb.Step]] = []
        self._break_after = break_after

    def StopCheck(self, requests, metadata=None):  # noqa: N802 -- the stub's method name
        self.streams.append([])
        return FakeCall(requests, self.streams[-1],
                        self._break_after if len(self.streams) == 1 else None)


def open_session(stub: FakeStub, **kwargs) -> Session:
    return Session(stub, "d", "e", None, step_deadline_s=5.0, open_deadline_s=5.0,
                   metadata=None, **kwargs)


def wait_until(condition, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)


def test_a_step_sends_its_plan_and_sensors_flattened():
    stub = FakeStub()
    with open_session(stub) as session:
        assert session.detector.sensors == SENSORS
        plan = np.array([[0.25], [0.5]])
        assert session.step([0.0], [0.25], planned_actions=plan, sensors=(1.5, 2.5)).accepted
        assert session.step([0.0], [0.25]).accepted
    sent, bare = stub.streams[0]
    assert list(sent.planned_actions) == [0.25, 0.5]
    assert list(sent.sensors) == pytest.approx([1.5, 2.5])
    assert len(bare.planned_actions) == 0 and len(bare.sensors) == 0, "None sends nothing"


def test_sensors_that_are_not_numbers_fail_closed_without_sending():
    stub = FakeStub()
    with open_session(stub) as session:
        decision = session.step([0.0], [0.25], sensors=["not", "numbers"])
    assert decision.stop and decision.fail_closed
    assert decision.fail_closed_cause == "INVALID_CLIENT_INPUT"
    assert stub.streams[0] == []


def test_the_replay_after_a_reconnect_resends_each_steps_plan_and_sensors():
    stub = FakeStub(break_after=2)
    with open_session(stub, reconnect=True) as session:
        for t in range(2):
            assert session.step([0.0], [0.25], planned_actions=[[t], [t + 0.5]],
                                sensors=[t + 1.0, t + 2.0]).accepted
        wait_until(lambda: session.broken)
        resumed = session.step([0.0], [0.25], planned_actions=[[7.0], [7.5]], sensors=[8.0, 9.0])
        assert resumed.accepted and resumed.resumed and session.reconnects == 1
    first, second = stub.streams
    assert len(first) == 2 and len(second) == 3
    assert second[:2] == first, "the replay resends every accepted step as it was sent"
    assert [list(s.sensors) for s in second] == [[1.0, 2.0], [2.0, 3.0], [8.0, 9.0]]
    assert [list(s.planned_actions) for s in second] == [[0.0, 0.5], [1.0, 1.5], [7.0, 7.5]]


class ScoringStub:
    """ScoreEpisodes: records the request, scores every step 0."""

    def __init__(self):
        self.requests: list[pb.ScoreEpisodesRequest] = []

    def ScoreEpisodes(self, request, timeout=None, metadata=None):  # noqa: N802
        self.requests.append(request)
        return pb.ScoreEpisodesResponse(episodes=[
            pb.EpisodeScores(episode_id=e.episode_id, scores=[0.0] * e.length)
            for e in request.episodes])


def test_score_episodes_sends_each_episodes_sensors():
    obs, act = np.zeros((3, 1)), np.zeros((3, 1))
    sensors = np.arange(6.0).reshape(3, 2)
    stub = ScoringStub()
    with StopCheckClient("localhost:1") as client:   # the channel never connects
        client._stub = stub
        scored = client.score_episodes("d", [(obs, act), (obs, act, None, sensors)])
    assert [len(s.scores) for s in scored] == [3, 3]
    bare, sensed = stub.requests[0].episodes
    assert len(bare.sensors) == 0
    assert list(sensed.sensors) == sensors.reshape(-1).tolist()

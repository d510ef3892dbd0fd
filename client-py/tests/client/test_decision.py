"""Pure client logic, no server: decisions, stickiness, the step ledger, episode inputs."""

from __future__ import annotations

import dataclasses
import math
import pickle

import grpc
import numpy as np
import pytest

from policystop.client import (CalibrationInfo, Decision, DetectorInfo, FailClosedCause,
                               PolicyStopError, SessionOpenError, StopReason)
from policystop.client.errors import ProtocolError
from policystop.client.ledger import StepLedger
from policystop.client.values import (as_float_vector, decision_from_proto, episode_arrays,
                                      episode_to_proto, fail_closed_decision)
from policystop.v1 import policystop_pb2 as pb


def step(index: int) -> pb.Step:
    return pb.Step(index=index, observation=[0.0], action=[0.0])


def answer(index: int, *, accepted: bool = True, stop: bool = False,
           reason: int = pb.STOP_REASON_UNSPECIFIED, stop_index: int | None = None,
           score: float | None = 1.5) -> pb.StepDecision:
    msg = pb.StepDecision(index=index, threshold=2.0, stop=stop, reason=reason, accepted=accepted,
                          server_latency_us=42)
    if score is not None:
        msg.score = score
    if stop_index is not None:
        msg.stop_index = stop_index
    return msg


def test_every_proto_stop_reason_has_a_client_name():
    for value in pb.StopReason.values():
        reason = StopReason.from_proto(value)
        assert f"STOP_REASON_{reason.value}" == pb.StopReason.Name(value)


def test_decision_from_proto_keeps_absent_fields_absent():
    d = decision_from_proto(answer(3, accepted=False, stop=True, score=None, stop_index=3,
                                   reason=pb.STOP_REASON_INVALID_SHAPE), None, 0.01)
    assert (d.index, d.stop, d.score, d.threshold, d.stop_index) == (3, True, None, 2.0, 3)
    assert d.reason == StopReason.INVALID_SHAPE == "INVALID_SHAPE"
    assert not d.fail_closed and d.fail_closed_cause is None and d.server_latency_us == 42
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.stop = False  # type: ignore[misc]


def test_server_decision_after_a_fail_closed_stop_stays_stopped():
    ledger = StepLedger()
    ledger.latch_fail_closed(4)
    d = decision_from_proto(answer(5), ledger.latch, 0.0)
    assert d.stop and d.reason == StopReason.FAIL_CLOSED and d.stop_index == 4
    assert d.accepted and d.score == 1.5 and not d.fail_closed


def test_server_stop_is_reported_as_the_server_reports_it():
    ledger = StepLedger()
    ledger.sent(step(0))
    msg = answer(0, stop=True, reason=pb.STOP_REASON_THRESHOLD_CROSSED, stop_index=0)
    ledger.answered(msg)
    d = decision_from_proto(msg, ledger.latch, 0.0)
    assert d.stop and d.reason == StopReason.THRESHOLD_CROSSED and d.stop_index == 0


def test_fail_closed_decision_is_a_stop_with_the_first_latched_reason():
    first = fail_closed_decision(7, FailClosedCause.DEADLINE_EXCEEDED, "late", None,
                                 grpc.StatusCode.DEADLINE_EXCEEDED)
    assert first.stop and first.fail_closed and not first.accepted
    assert first.reason == StopReason.FAIL_CLOSED and first.stop_index == 7
    assert first.score is None and first.threshold is None
    ledger = StepLedger()
    ledger.sent(step(0))
    ledger.answered(answer(0, stop=True, reason=pb.STOP_REASON_THRESHOLD_CROSSED, stop_index=0))
    later = fail_closed_decision(1, FailClosedCause.UNAVAILABLE, "gone", ledger.latch)
    assert later.reason == StopReason.THRESHOLD_CROSSED and later.stop_index == 0


def test_ledger_advances_only_on_accepted_steps():
    ledger = StepLedger()
    ledger.sent(step(0))
    ledger.answered(answer(0, accepted=False, stop=True, reason=pb.STOP_REASON_INVALID_SHAPE,
                           stop_index=0, score=None))
    assert ledger.next_index == 0 and ledger.accepted_steps == []
    ledger.sent(step(0))
    ledger.answered(answer(0))
    assert ledger.next_index == 1 and [s.index for s in ledger.accepted_steps] == [0]
    assert ledger.latch.reason == StopReason.INVALID_SHAPE and ledger.latch.index == 0


def test_ledger_tells_a_late_answer_from_the_current_one_with_the_same_index():
    # Step 1 is sent, misses its deadline, and the caller re-sends index 1 explicitly: the first
    # answer for index 1 belongs to the first attempt, not to the current one.
    ledger = StepLedger()
    first_attempt = ledger.sent(step(1))
    current = ledger.sent(step(1))
    assert ledger.answered(answer(1, accepted=False, score=None, stop=True,
                                  reason=pb.STOP_REASON_STEP_OUT_OF_ORDER)) == first_attempt
    assert ledger.outstanding == 1
    assert ledger.answered(answer(1)) == current
    assert ledger.outstanding == 0


def test_ledger_rejects_answers_that_fit_no_request():
    ledger = StepLedger()
    with pytest.raises(ProtocolError):
        ledger.answered(answer(0))
    ledger.sent(step(0))
    with pytest.raises(ProtocolError):
        ledger.answered(answer(1))


def test_as_float_vector_flattens_and_keeps_non_finite_values():
    values = as_float_vector(np.array([[1.0, np.nan], [np.inf, -2.5]]))
    assert values[0] == 1.0 and math.isnan(values[1]) and values[2] == math.inf
    assert values[3] == -2.5
    assert as_float_vector([1, 2]) == [1.0, 2.0]
    with pytest.raises(ValueError):
        as_float_vector(["not a number"])


def test_episode_arrays_from_pairs_and_objects():
    @dataclasses.dataclass
    class Recorded:
        state: np.ndarray
        action: np.ndarray

    obs, act = np.ones((4, 3)), np.zeros((4, 2))
    for episode in ((obs, act), Recorded(obs, act), (obs, act, None), (obs, act, None, None)):
        o, a, plan, sensors = episode_arrays(episode)
        assert o.dtype == a.dtype == np.float32 and o.shape == (4, 3) and a.shape == (4, 2)
        assert plan is None and sensors is None
    with pytest.raises(ValueError):
        episode_arrays((np.ones(3), np.ones((3, 1))))
    proto = episode_to_proto("e", obs.astype(np.float32), act.astype(np.float32))
    assert proto.length == 4 and len(proto.observations) == 12 and len(proto.actions) == 8
    assert len(proto.planned_actions) == 0 and len(proto.sensors) == 0


def test_episode_arrays_carry_a_plan_of_t_by_h_by_act_dim():
    @dataclasses.dataclass
    class Planned:
        state: np.ndarray
        action: np.ndarray
        planned_actions: np.ndarray

    obs, act = np.ones((4, 3)), np.zeros((4, 2))
    plan = np.arange(4 * 5 * 2, dtype=np.float64).reshape(4, 5, 2)
    for episode in ((obs, act, plan), Planned(obs, act, plan), (obs, act, plan, None)):
        _, _, p, sensors = episode_arrays(episode)
        assert p.dtype == np.float32 and p.shape == (4, 5, 2) and sensors is None
    for bad in (plan.reshape(4, 10), plan[:3]):
        with pytest.raises(ValueError, match="planned_actions"):
            episode_arrays((obs, act, bad))
    with pytest.raises(ValueError, match="5 items"):
        episode_arrays((obs, act, plan, None, plan))
    proto = episode_to_proto("e", *episode_arrays((obs, act, plan)))
    assert list(proto.planned_actions) == plan.reshape(-1).tolist(), "row-major [T, H, act_dim]"
    assert len(proto.sensors) == 0


def test_episode_arrays_carry_sensors_of_t_by_s():
    @dataclasses.dataclass
    class Sensed:
        state: np.ndarray
        action: np.ndarray
        sensors: np.ndarray

    @dataclasses.dataclass
    class PlannedAndSensed(Sensed):
        planned_actions: np.ndarray

    obs, act = np.ones((4, 3)), np.zeros((4, 2))
    plan = np.zeros((4, 5, 2))
    sensors = np.arange(4 * 3, dtype=np.float64).reshape(4, 3)
    for episode, planned in (((obs, act, None, sensors), False), (Sensed(obs, act, sensors), False),
                             ((obs, act, plan, sensors), True),
                             (PlannedAndSensed(obs, act, sensors, plan), True)):
        _, _, p, s = episode_arrays(episode)
        assert s.dtype == np.float32 and s.shape == (4, 3)
        assert (p is not None) == planned
    for bad in (sensors.reshape(-1), sensors[:3], sensors.reshape(4, 3, 1)):
        with pytest.raises(ValueError, match=r"sensors must be \[T, S\] with T = 4"):
            episode_arrays((obs, act, None, bad))
    proto = episode_to_proto("e", *episode_arrays((obs, act, None, sensors)))
    assert list(proto.sensors) == sensors.reshape(-1).tolist(), "row-major [T, S]"
    assert len(proto.planned_actions) == 0


def test_detector_info_from_proto():
    info = pb.DetectorInfo(name="d", kind="k", obs_dim=3, act_dim=2, max_horizon=2,
                           aggregation=pb.AGGREGATION_RUNNING_MAX, module_sha256="ab",
                           torch_version="2.13.0", schema_version=1)
    assert DetectorInfo.from_proto(info).calibration is None
    assert DetectorInfo.from_proto(info).aggregation == "running_max"
    assert DetectorInfo.from_proto(info).plan_steps == 0, "a detector that needs no plan"
    assert DetectorInfo.from_proto(info).sensors == (), "a detector that needs no sensors"
    info.plan_steps = 8
    assert DetectorInfo.from_proto(info).plan_steps == 8
    info.sensors.extend(["tool_force", "link_force"])
    assert DetectorInfo.from_proto(info).sensors == ("tool_force", "link_force"), "in order"
    info.aggregation = pb.AGGREGATION_INSTANTANEOUS
    info.calibration.CopyFrom(pb.Calibration(method="m", alpha=0.05, n_episodes=9,
                                             source="rollouts", thresholds=[1.0, 2.0]))
    converted = DetectorInfo.from_proto(info)
    assert converted.aggregation == "instantaneous"
    # An older server or bundle sends no conformal count: 0 on the wire, None here.
    assert converted.calibration == CalibrationInfo("m", 0.05, 9, "rollouts", (1.0, 2.0), None)
    info.calibration.n_conformal = 5
    assert DetectorInfo.from_proto(info).calibration.n_conformal == 5
    assert isinstance(converted, DetectorInfo) and not isinstance(converted, Decision)


@pytest.mark.parametrize("cls", [PolicyStopError, SessionOpenError])
def test_errors_cross_process_boundaries_intact(cls):
    """A worker process's error reaches its parent (an unpicklable one hangs a multiprocessing
    pool: its result thread dies)."""
    error = cls(grpc.StatusCode.ALREADY_EXISTS, "episode `a/guarded-1` is already open", rpc="StopCheck")
    copy = pickle.loads(pickle.dumps(error))
    assert type(copy) is cls
    assert (copy.code, copy.details, copy.rpc, str(copy)) == (error.code, error.details, error.rpc, str(error))

"""What the client hands back (decisions, detector descriptions, episode scores) and how those
values come from and go to the protocol's messages.

`Decision` is the one answer a controller acts on, whether the server decided it or the client
failed closed on its own; stickiness is settled here, when a decision is made from a server answer,
because only the client knows of its own fail-closed stops.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import grpc
import numpy as np

from policystop.v1 import policystop_pb2 as pb


class StopReason(enum.StrEnum):
    """Why a decision says stop: the server's `StopReason` without its prefix, plus FAIL_CLOSED."""

    UNSPECIFIED = "UNSPECIFIED"
    THRESHOLD_CROSSED = "THRESHOLD_CROSSED"
    INVALID_SHAPE = "INVALID_SHAPE"
    NON_FINITE_INPUT = "NON_FINITE_INPUT"
    STEP_OUT_OF_ORDER = "STEP_OUT_OF_ORDER"
    HORIZON_EXCEEDED = "HORIZON_EXCEEDED"
    DETECTOR_FAILURE = "DETECTOR_FAILURE"
    # The detector needs an input the step did not send (planned_actions, sensors).
    MISSING_INPUT = "MISSING_INPUT"
    # Client side only: the session stopped because the server could not answer in time or at all.
    FAIL_CLOSED = "FAIL_CLOSED"

    @classmethod
    def from_proto(cls, value: int) -> "StopReason":
        name = pb.StopReason.Name(value)  # ValueError for a value this client does not know
        return cls(name.removeprefix("STOP_REASON_"))


class FailClosedCause(enum.StrEnum):
    """Why the client answered STOP on its own instead of relaying a server decision."""

    # No answer within the step deadline (the stream may still be fine; the late answer is dropped).
    DEADLINE_EXCEEDED = "DEADLINE_EXCEEDED"
    # The stream ended with UNAVAILABLE (server down, connection lost, server shutting down).
    UNAVAILABLE = "UNAVAILABLE"
    # The stream ended with another gRPC status (see `Decision.status_code`).
    RPC_ERROR = "RPC_ERROR"
    # The server ended the stream with OK while the client still wanted to step.
    STREAM_ENDED = "STREAM_ENDED"
    # The server answered something the protocol does not allow (wrong index, a second `opened`).
    PROTOCOL_ERROR = "PROTOCOL_ERROR"
    # step() after close().
    SESSION_CLOSED = "SESSION_CLOSED"
    # The observation/action/plan/sensors could not be turned into float vectors; nothing was
    # sent.
    INVALID_CLIENT_INPUT = "INVALID_CLIENT_INPUT"
    # A reconnect's replay did not reproduce the recorded decisions (another detector bundle, other
    # scores): the session stays broken for good.
    REPLAY_MISMATCH = "REPLAY_MISMATCH"


@dataclasses.dataclass(frozen=True)
class Decision:
    """The answer to one step: the server's `StepDecision`, or a client-side fail-closed STOP."""

    index: int
    stop: bool
    # Aggregated prefix score; None when the server rejected the step or the client failed closed.
    score: float | None
    # Threshold in force at this step (+inf past the calibrated horizon); None when fail-closed.
    threshold: float | None
    # The cause that first latched stop in this session (UNSPECIFIED while not stopped).
    reason: StopReason
    # The step at which stop latched; None while not stopped.
    stop_index: int | None
    # Whether the server buffered and scored this step.
    accepted: bool
    # Why the step was rejected or why the client failed closed, for people.
    detail: str
    server_latency_us: int
    fail_closed: bool = False
    fail_closed_cause: FailClosedCause | None = None
    # The gRPC status that ended the stream, where that is why the client failed closed.
    status_code: grpc.StatusCode | None = None
    # Client-observed time from sending the step (or entering step()) to this decision.
    client_latency_s: float = 0.0
    # A server decision on a stream that the client reopened and replayed after an outage.
    resumed: bool = False


@dataclasses.dataclass(frozen=True)
class CalibrationInfo:
    method: str
    alpha: float
    n_episodes: int
    source: str
    thresholds: tuple[float, ...]
    # Episodes that set the conformal quantile; None where the bundle does not say.
    n_conformal: int | None


@dataclasses.dataclass(frozen=True)
class DetectorInfo:
    name: str
    kind: str
    obs_dim: int
    act_dim: int
    max_horizon: int
    # As in the manifest: "instantaneous" or "running_max" ("unspecified" if the server says so).
    aggregation: str
    calibration: CalibrationInfo | None
    module_sha256: str
    torch_version: str
    schema_version: int
    # Rows of the policy's planned chunk the detector needs with every step (`Session.step`'s
    # `planned_actions`, [plan_steps, act_dim]); 0: it needs none.
    plan_steps: int = 0
    # Names of the monitor sensor channels the detector needs with every step (`Session.step`'s
    # `sensors`, in this order); empty: it needs none.
    sensors: tuple[str, ...] = ()

    @classmethod
    def from_proto(cls, info: pb.DetectorInfo) -> "DetectorInfo":
        calibration = None
        if info.HasField("calibration"):
            c = info.calibration
            calibration = CalibrationInfo(method=c.method, alpha=c.alpha, n_episodes=c.n_episodes,
                                          source=c.source, thresholds=tuple(c.thresholds),
                                          n_conformal=c.n_conformal or None)
        aggregation = pb.Aggregation.Name(info.aggregation).removeprefix("AGGREGATION_").lower()
        return cls(name=info.name, kind=info.kind, obs_dim=info.obs_dim, act_dim=info.act_dim,
                   max_horizon=info.max_horizon, aggregation=aggregation, calibration=calibration,
                   module_sha256=info.module_sha256, torch_version=info.torch_version,
                   schema_version=info.schema_version, plan_steps=info.plan_steps,
                   sensors=tuple(info.sensors))


@dataclasses.dataclass(frozen=True)
class EpisodeScores:
    episode_id: str
    # Aggregated score after every step, float32 [T].
    scores: np.ndarray
    # First step whose score exceeds its threshold; None if none or the detector is uncalibrated.
    stop_index: int | None



def as_float_vector(values: Any) -> list[float]:
    """A flat list of floats for a proto `repeated float`.

    NaN/Inf pass through: judging the input is the server's job (NON_FINITE_INPUT).
    """
    array = np.asarray(values, dtype=np.float32)
    return array.reshape(-1).tolist()


def per_step_array(values: Any, name: str, shape: str, ndim: int,
                   length: int) -> np.ndarray | None:
    """An optional per-step input of an episode as float32 (None stays None), refused unless it
    has `ndim` dimensions and `length` rows, one per step; `shape` describes it to people."""
    if values is None:
        return None
    array = np.asarray(values, dtype=np.float32)
    if array.ndim != ndim or array.shape[0] != length:
        raise ValueError(f"{name} must be {shape} with T = {length}; got {array.shape}")
    return array


def episode_arrays(episode: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None,
                                          np.ndarray | None]:
    """(obs [T,Do], act [T,Da], plan [T,H,Da] or None, sensors [T,S] or None) float32 from a pair
    (obs, act), a triple (obs, act, plan), a 4-tuple (obs, act, plan, sensors) or an object with
    `.state`/`.action` and optionally `.planned_actions` and `.sensors`; a plan or sensors of None
    is none."""
    if hasattr(episode, "state") and hasattr(episode, "action"):
        obs, act = episode.state, episode.action
        plan, sensors = getattr(episode, "planned_actions", None), getattr(episode, "sensors", None)
    else:
        obs, act, *rest = episode
        if len(rest) > 2:
            raise ValueError(f"an episode is (obs, act), (obs, act, plan) or "
                             f"(obs, act, plan, sensors), not {2 + len(rest)} items")
        plan, sensors = (*rest, None, None)[:2]
    obs = np.asarray(obs, dtype=np.float32)
    act = np.asarray(act, dtype=np.float32)
    if obs.ndim != 2 or act.ndim != 2:
        raise ValueError(f"episode arrays must be [T, D]; got obs {obs.shape}, act {act.shape}")
    length = obs.shape[0]
    return (obs, act, per_step_array(plan, "planned_actions", "[T, H, act_dim]", 3, length),
            per_step_array(sensors, "sensors", "[T, S]", 2, length))


def episode_to_proto(episode_id: str, obs: np.ndarray, act: np.ndarray,
                     plan: np.ndarray | None = None,
                     sensors: np.ndarray | None = None) -> pb.Episode:
    # The server checks that T matches the array sizes, so `length` comes from the observations.
    episode = pb.Episode(episode_id=episode_id, length=obs.shape[0],
                         observations=obs.reshape(-1).tolist(), actions=act.reshape(-1).tolist())
    if plan is not None:
        episode.planned_actions.extend(plan.reshape(-1).tolist())
    if sensors is not None:
        episode.sensors.extend(sensors.reshape(-1).tolist())
    return episode


@dataclasses.dataclass(frozen=True)
class Latch:
    """The first stop of a session: its reason and step."""

    reason: StopReason
    index: int


def decision_from_proto(msg: pb.StepDecision, latch: Latch | None,
                        client_latency_s: float, *, resumed: bool = False) -> Decision:
    """A server decision, made sticky with respect to an earlier client-side (fail-closed) stop.

    The server's own stops are sticky in its answers already; a fail-closed stop is one the server
    knows nothing of, so the client reports it as the session's first stop from then on. On a
    `resumed` (reopened and replayed) stream the server knows only the replayed steps, not a stop
    that a rejected step latched on the old stream, so there every latch of the client holds.
    """
    reason = StopReason.from_proto(msg.reason)
    stop_index = msg.stop_index if msg.HasField("stop_index") else None
    stop = msg.stop
    if latch is not None and (resumed or latch.reason == StopReason.FAIL_CLOSED):
        stop, reason, stop_index = True, latch.reason, latch.index
    return Decision(index=msg.index, stop=stop, score=msg.score if msg.HasField("score") else None,
                    threshold=msg.threshold, reason=reason, stop_index=stop_index,
                    accepted=msg.accepted, detail=msg.detail,
                    server_latency_us=msg.server_latency_us, client_latency_s=client_latency_s,
                    resumed=resumed)


def fail_closed_decision(index: int, cause: FailClosedCause, detail: str, latch: Latch | None,
                         status_code: grpc.StatusCode | None = None,
                         client_latency_s: float = 0.0) -> Decision:
    reason, stop_index = (latch.reason, latch.index) if latch else (StopReason.FAIL_CLOSED, index)
    return Decision(index=index, stop=True, score=None, threshold=None, reason=reason,
                    stop_index=stop_index, accepted=False, detail=detail, server_latency_us=0,
                    fail_closed=True, fail_closed_cause=cause, status_code=status_code,
                    client_latency_s=client_latency_s)


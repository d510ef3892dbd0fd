"""`StopCheckClient`: a channel to one policystop server, the sessions opened on it and the unary
calls (scoring whole episodes, describing detectors).

Credentials and channel options are settled here once, so every session and call made through
one client shares its connection, its security and the channel's own reconnect backoff.
"""

from __future__ import annotations

import math
import os
import weakref
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import grpc
import numpy as np

from policystop.client.errors import PolicyStopError
from policystop.client.reconnect import DEFAULT_RECONNECT_BACKOFF_S
from policystop.client.session import Session
from policystop.client.values import (DetectorInfo, EpisodeScores, episode_arrays,
                                      episode_to_proto)
from policystop.v1 import policystop_pb2 as pb
from policystop.v1 import policystop_pb2_grpc as pb_grpc

# The channel's own reconnect backoff (gRPC's default grows to 120 s): a monitor whose server came
# back must notice within about a second. gRPC reads `min_reconnect_backoff_ms` as the time a
# connection attempt gets to finish its handshake (not as a backoff): a loaded server or host can
# take well over 100 ms to send its SETTINGS frame, so it gets the open deadline's 5 s. Options
# passed by the caller win.
DEFAULT_CHANNEL_OPTIONS = (
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 1000),
    ("grpc.min_reconnect_backoff_ms", 5000),
)


def read_pem(value: bytes | str | os.PathLike | None) -> bytes | None:
    """PEM bytes as given, or read from a path."""
    if value is None or isinstance(value, bytes):
        return value
    with open(value, "rb") as f:
        return f.read()


class StopCheckClient:
    """A channel to one policystop server.

    Security (SECURITY.md): `token` sends `authorization: Bearer <token>` with every call;
    `root_certificates` (PEM bytes or a path; `tls=True` alone uses the system roots) makes the
    channel TLS; `certificate_chain` + `private_key` add a client certificate for mutual TLS.
    """

    def __init__(self, target: str, *, step_deadline_s: float = 0.1, open_deadline_s: float = 5.0,
                 metadata: Sequence[tuple[str, str]] | None = None,
                 channel_options: Sequence[tuple[str, Any]] | None = None,
                 token: str | None = None, tls: bool = False,
                 root_certificates: bytes | str | os.PathLike | None = None,
                 certificate_chain: bytes | str | os.PathLike | None = None,
                 private_key: bytes | str | os.PathLike | None = None,
                 reconnect: bool = False,
                 reconnect_backoff_s: tuple[float, float] = DEFAULT_RECONNECT_BACKOFF_S):
        if not (step_deadline_s > 0 and math.isfinite(step_deadline_s)):
            raise ValueError(f"step_deadline_s must be a positive number, got {step_deadline_s}")
        if (certificate_chain is None) != (private_key is None):
            raise ValueError("a client certificate needs both certificate_chain and private_key")
        self.target = target
        self.step_deadline_s = step_deadline_s
        self.open_deadline_s = open_deadline_s
        self.reconnect = reconnect
        self.reconnect_backoff_s = reconnect_backoff_s
        metadata = list(metadata or ())
        if token is not None:
            metadata.append(("authorization", f"Bearer {token}"))
        self._metadata = tuple(metadata) if metadata else None
        given = {name for name, _ in channel_options or ()}
        options = [*(o for o in DEFAULT_CHANNEL_OPTIONS if o[0] not in given),
                   *(channel_options or ())]
        if tls or root_certificates is not None or certificate_chain is not None:
            credentials = grpc.ssl_channel_credentials(
                root_certificates=read_pem(root_certificates),
                private_key=read_pem(private_key), certificate_chain=read_pem(certificate_chain))
            self._channel = grpc.secure_channel(target, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = pb_grpc.PolicyStopStub(self._channel)
        self._sessions: weakref.WeakSet[Session] = weakref.WeakSet()

    def open_session(self, detector: str, episode_id: str,
                     labels: Mapping[str, str] | None = None, *,
                     step_deadline_s: float | None = None,
                     reconnect: bool | None = None) -> Session:
        """Opens a StopCheck session; raises SessionOpenError (with `.code`) if refused.

        `reconnect` (default: the client's) makes the session reopen and replay itself after its
        stream breaks (see the module docstring); the halt it answered meanwhile stays sticky
        until `Session.resume()`.
        """
        session = Session(self._stub, detector, episode_id, labels,
                          step_deadline_s=step_deadline_s or self.step_deadline_s,
                          open_deadline_s=self.open_deadline_s, metadata=self._metadata,
                          reconnect=self.reconnect if reconnect is None else reconnect,
                          reconnect_backoff_s=self.reconnect_backoff_s)
        self._sessions.add(session)
        return session

    def score_episodes(self, detector: str, episodes: Iterable[Any],
                       timeout_s: float = 30.0) -> list[EpisodeScores]:
        """Scores whole episodes: (obs [T,Do], act [T,Da]) pairs, (obs, act, plan) triples,
        (obs, act, plan, sensors) 4-tuples or objects with .state/.action and optionally
        .planned_actions and .sensors.

        The plan, [T, plan_steps, act_dim], is every step's planned chunk: a detector whose
        `plan_steps` > 0 refuses an episode without it (INVALID_ARGUMENT), any other ignores it.
        The sensors, [T, len(detector.sensors)], are every step's monitor sensor readings: a
        detector that declares sensors refuses an episode without them (INVALID_ARGUMENT), any
        other ignores them. A plan or sensors of None is none. Episode ids are the objects'
        `episode_id` attribute where they have one, else their position. Raises PolicyStopError
        (INVALID_ARGUMENT, NOT_FOUND, ...).
        """
        protos = []
        for position, episode in enumerate(episodes):
            episode_id = str(getattr(episode, "episode_id", position))
            protos.append(episode_to_proto(episode_id, *episode_arrays(episode)))
        request = pb.ScoreEpisodesRequest(detector=detector, episodes=protos)
        response = self._unary("ScoreEpisodes", request, timeout_s)
        by_id = {e.episode_id: e for e in response.episodes}
        if len(by_id) != len(protos) or any(p.episode_id not in by_id for p in protos):
            raise PolicyStopError(grpc.StatusCode.INTERNAL,
                                  "response episodes do not match the request", rpc="ScoreEpisodes")
        results = []
        for proto in protos:
            scored = by_id[proto.episode_id]
            results.append(EpisodeScores(
                episode_id=proto.episode_id, scores=np.asarray(scored.scores, dtype=np.float32),
                stop_index=scored.stop_index if scored.HasField("stop_index") else None))
        return results

    def list_detectors(self, timeout_s: float = 5.0) -> list[DetectorInfo]:
        response = self._unary("ListDetectors", pb.ListDetectorsRequest(), timeout_s)
        return [DetectorInfo.from_proto(d) for d in response.detectors]

    def get_detector(self, name: str, timeout_s: float = 5.0) -> DetectorInfo:
        return DetectorInfo.from_proto(
            self._unary("GetDetector", pb.GetDetectorRequest(name=name), timeout_s))

    def _unary(self, rpc: str, request: Any, timeout_s: float) -> Any:
        try:
            return getattr(self._stub, rpc)(request, timeout=timeout_s, metadata=self._metadata)
        except grpc.RpcError as error:
            raise PolicyStopError.from_rpc_error(error, rpc) from None

    def close(self) -> None:
        """Closes every open session, then the channel."""
        for session in list(self._sessions):
            session.close()
        self._channel.close()

    def __enter__(self) -> "StopCheckClient":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

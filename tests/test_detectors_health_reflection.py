"""ListDetectors/GetDetector against the manifests, grpc health, reflection v1 and v1alpha, metrics,
and that the installed stubs were generated from the current proto/ files."""

from __future__ import annotations

import hashlib
import importlib.resources
import re
from pathlib import Path

import grpc
import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from grpc_health.v1 import health_pb2
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from tests.fixtures import make_bundles as mb
from tests.servers import REPO, health_status
from policystop.bundle import read_manifest, sha256_file
from policystop.client import PolicyStopError, SessionOpenError

SERVICE = "policystop.v1.PolicyStop"
SERVING = health_pb2.HealthCheckResponse.SERVING


# ----------------------------------------------------------------------------------------------
# ListDetectors / GetDetector
# ----------------------------------------------------------------------------------------------

def assert_matches_manifest(info, fixtures):
    manifest = read_manifest(fixtures.bundle(info.name))
    assert info.kind == manifest.kind
    assert (info.obs_dim, info.act_dim, info.max_horizon) == (
        manifest.obs_dim, manifest.act_dim, manifest.max_horizon)
    assert info.aggregation == manifest.aggregation
    assert info.module_sha256 == manifest.module_sha256
    assert info.module_sha256 == sha256_file(fixtures.bundle(info.name) / manifest.module_file)
    assert info.torch_version == manifest.torch_version
    assert info.schema_version == manifest.schema_version == 1
    if manifest.calibration is None:
        assert info.calibration is None
        return
    c, m = info.calibration, manifest.calibration
    assert m.n_conformal is not None  # so that the comparison below shows the field crossing
    assert (c.method, c.alpha, c.n_episodes, c.n_conformal, c.source) == (
        m.method, m.alpha, m.n_episodes, m.n_conformal, m.source)
    np.testing.assert_array_equal(np.float32(c.thresholds), np.float32(m.thresholds))


def test_list_detectors_lists_exactly_the_serving_bundles(client, fixtures):
    infos = client.list_detectors()
    assert sorted(i.name for i in infos) == sorted(mb.SERVING_BUNDLES)
    for info in infos:
        assert_matches_manifest(info, fixtures)


@pytest.mark.parametrize("name", mb.SERVING_BUNDLES)
def test_get_detector_matches_manifest_and_list(client, fixtures, name):
    info = client.get_detector(name)
    assert info.name == name
    assert_matches_manifest(info, fixtures)
    assert info == next(i for i in client.list_detectors() if i.name == name)


@pytest.mark.parametrize("name", ["no-such-detector", *mb.CORRUPT_BUNDLES])
def test_get_detector_unknown_or_refused_is_not_found(client, name):
    with pytest.raises(PolicyStopError) as raised:
        client.get_detector(name)
    assert raised.value.code == grpc.StatusCode.NOT_FOUND


def test_session_opened_carries_the_detector_info(client, episode_id):
    with client.open_session(mb.INST, episode_id) as session:
        assert session.detector == client.get_detector(mb.INST)
        assert session.max_episode_steps == 50
        assert session.idle_timeout_ms == 10000   # the documented default


# ----------------------------------------------------------------------------------------------
# Health
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("service", ["", SERVICE])
def test_health_overall_serving(server, service):
    assert health_status(server.target, service) == SERVING


@pytest.mark.parametrize("name", mb.SERVING_BUNDLES)
def test_health_per_detector_serving(server, name):
    assert health_status(server.target, f"policystop.detector.{name}") == SERVING


@pytest.mark.parametrize("name", [*mb.CORRUPT_BUNDLES, "no-such-detector"])
def test_health_refused_or_unknown_detector_not_found(server, name):
    with pytest.raises(grpc.RpcError) as raised:
        health_status(server.target, f"policystop.detector.{name}")
    assert raised.value.code() == grpc.StatusCode.NOT_FOUND


# A word the refusal's log line must contain to name its reason (docs/server.md: "its refusal is
# logged with the reason").
REFUSAL_REASON_WORDS = {
    "corrupt-hash": "sha256",
    "corrupt-manifest": "manifest",
    "corrupt-schema": "schema_version",
    "corrupt-shape": "shape",
}


def strip_ansi(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


@pytest.mark.parametrize("name", mb.CORRUPT_BUNDLES)
def test_refused_bundle_is_logged_with_its_reason_and_not_openable(server, client, name):
    lines = [line for line in strip_ansi(server.log()).splitlines()
             if re.search(rf"\b{re.escape(name)}\b", line) and "refused" in line]
    assert lines, f"no log line says that bundle {name} was refused"
    assert any(REFUSAL_REASON_WORDS[name] in line for line in lines), lines
    with pytest.raises(SessionOpenError) as raised:
        client.open_session(name, f"ep-refused-{name}")
    assert raised.value.code == grpc.StatusCode.NOT_FOUND


# ----------------------------------------------------------------------------------------------
# Reflection
# ----------------------------------------------------------------------------------------------

# v1 and v1alpha messages are identical on the wire; grpcio-reflection ships only v1alpha classes.
REFLECTION_METHODS = {
    "v1": "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
    "v1alpha": "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
}


def reflect(target: str, version: str, request: reflection_pb2.ServerReflectionRequest):
    with grpc.insecure_channel(target) as channel:
        if version == "v1alpha":   # the stock client stub, to be sure it is the real service
            call = reflection_pb2_grpc.ServerReflectionStub(channel).ServerReflectionInfo
        else:
            call = channel.stream_stream(
                REFLECTION_METHODS[version],
                request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
                response_deserializer=reflection_pb2.ServerReflectionResponse.FromString)
        [response] = list(call(iter([request]), timeout=5))
    return response


@pytest.mark.parametrize("version", REFLECTION_METHODS)
def test_reflection_lists_services(server, version):
    response = reflect(server.target, version,
                       reflection_pb2.ServerReflectionRequest(list_services=""))
    names = {s.name for s in response.list_services_response.service}
    assert SERVICE in names
    assert "grpc.health.v1.Health" in names


@pytest.mark.parametrize("version", REFLECTION_METHODS)
def test_reflection_describes_the_service(server, version):
    response = reflect(server.target, version,
                       reflection_pb2.ServerReflectionRequest(file_containing_symbol=SERVICE))
    files = [descriptor_pb2.FileDescriptorProto.FromString(raw)
             for raw in response.file_descriptor_response.file_descriptor_proto]
    services = {f"{f.package}.{s.name}": s for f in files for s in f.service}
    methods = {m.name: m for m in services[SERVICE].method}
    assert set(methods) == {"StopCheck", "ScoreEpisodes", "ListDetectors", "GetDetector"}
    assert methods["StopCheck"].client_streaming and methods["StopCheck"].server_streaming


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------

DOCUMENTED_METRICS = {
    "policystop_step_latency_seconds": "histogram",
    "policystop_sessions_open": "gauge",
    "policystop_stops_total": "counter",
    "policystop_rpc_errors_total": "counter",
    "policystop_score_episodes_total": "counter",
    "policystop_bundles_loaded": "gauge",
    "policystop_bundles_refused": "gauge",
}


def metric_value(text: str, name: str, labels: dict[str, str] | None = None) -> float:
    """The value of the sample `name{labels...}` (labels matched as a subset)."""
    for line in text.splitlines():
        match = re.match(rf"^{re.escape(name)}(\{{(.*)\}})?\s+(\S+)", line)
        if not match:
            continue
        present = dict(re.findall(r'(\w+)="([^"]*)"', match.group(2) or ""))
        if all(present.get(k) == v for k, v in (labels or {}).items()):
            return float(match.group(3))
    raise AssertionError(f"no sample {name}{labels or ''} in metrics:\n{text}")


def test_metrics_expose_documented_names_after_traffic(server, client, fixtures, episode_id):
    stats = fixtures.statistics
    obs, act = mb.planted_episode(stats, seed=50, length=5, at=1)
    with client.open_session(mb.RUNMAX, episode_id) as session:
        assert [session.step(o, a).stop for o, a in zip(obs, act)] == [False] + [True] * 4
        open_text = server.metrics()
    with pytest.raises(SessionOpenError):
        client.open_session("no-such-detector", episode_id + "-unknown")
    client.score_episodes(mb.RUNMAX, [mb.normal_episode(stats, seed=51, length=5)])
    text = server.metrics()

    for name, kind in DOCUMENTED_METRICS.items():
        assert re.search(rf"^# TYPE {name} {kind}$", text, re.M), f"# TYPE {name} {kind} missing"
    assert metric_value(open_text, "policystop_sessions_open") >= 1
    assert metric_value(text, "policystop_bundles_loaded") == len(mb.SERVING_BUNDLES)
    assert metric_value(text, "policystop_bundles_refused") == len(mb.CORRUPT_BUNDLES)
    assert metric_value(text, "policystop_step_latency_seconds_count",
                        {"detector": mb.RUNMAX}) >= 5
    assert metric_value(text, "policystop_stops_total", {"detector": mb.RUNMAX}) >= 1
    assert metric_value(text, "policystop_score_episodes_total", {"detector": mb.RUNMAX}) >= 1
    assert metric_value(text, "policystop_rpc_errors_total", {"rpc": "StopCheck"}) >= 1


# ----------------------------------------------------------------------------------------------
# Stubs
# ----------------------------------------------------------------------------------------------

def proto_digest(root: Path) -> str:
    """client-py/setup.py's proto_digest, repeated: importing setup.py would run setup()."""
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.proto")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def test_installed_stubs_are_generated_from_current_proto():
    recorded = importlib.resources.files("policystop.v1").joinpath("PROTO_SHA256").read_text()
    assert recorded.strip() == proto_digest(REPO / "proto"), \
        "stale stubs: reinstall client-py (pip install -e client-py) to regenerate them"

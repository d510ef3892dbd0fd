"""The two server settings a fleet needs, end to end through the real binary: `--device` (a CUDA
device libtorch cannot see is refused before the server serves; `cpu` is the default) and
`--replica-id` (every StopCheck and ScoreEpisodes response names the replica that answered)."""

from __future__ import annotations

import subprocess

import grpc
import pytest

from tests.fixtures import make_bundles as mb
from tests.servers import SERVER_BIN, start_server
from tests.test_faults import copy_bundles
from policystop.client import StopCheckClient
from policystop.serve import server_environment
from policystop.v1 import policystop_pb2 as pb
from policystop.v1 import policystop_pb2_grpc as pb_grpc


def run_server(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(SERVER_BIN), "--listen", "127.0.0.1:0", "--metrics-listen", "off",
                           *args], capture_output=True, text=True, timeout=timeout_s,
                          env=server_environment())


def test_a_cuda_device_libtorch_cannot_see_is_refused_before_serving(fixtures, tmp_path):
    models = copy_bundles(fixtures, tmp_path / "models", mb.RUNMAX)
    # No machine has 64 GPUs: the check holds with or without one.
    out = run_server("--models-dir", str(models), "--device", "cuda:63")
    assert out.returncode != 0, out
    assert "device cuda:63 was asked for, but libtorch sees" in out.stderr, out.stderr
    assert "gRPC listening" not in out.stdout + out.stderr, "it must fail before it listens"


@pytest.mark.parametrize("device", ["tpu", "cuda:x", "cuda:-1"])
def test_a_malformed_device_is_a_configuration_error(tmp_path, device):
    out = run_server("--models-dir", str(tmp_path), "--device", device)
    assert out.returncode == 2, out
    assert f"invalid device `{device}`" in out.stderr, out.stderr


def test_the_device_can_come_from_the_config_file(fixtures, tmp_path):
    config = tmp_path / "server.toml"
    config.write_text('[inference]\ndevice = "cuda:63"\n')
    out = run_server("--config", str(config), "--models-dir", str(tmp_path))
    assert out.returncode != 0 and "device cuda:63 was asked for" in out.stderr, out.stderr


def test_every_response_names_the_replica_that_answered(fixtures, server_logs, tmp_path):
    models = copy_bundles(fixtures, tmp_path / "models", mb.RUNMAX)
    server = start_server(models, server_logs, "replica-header", "--replica-id", "replica-7",
                          "--device", "cpu")
    try:
        stats = fixtures.statistics
        obs, act = mb.normal_episode(stats, seed=1, length=5)
        with StopCheckClient(server.target, step_deadline_s=5.0) as client:
            session = client.open_session(mb.RUNMAX, "replica-header")
            assert session.replica == "replica-7"
            assert session.step(obs[0], act[0]).accepted
            session.close()
        with grpc.insecure_channel(server.target) as channel:
            stub = pb_grpc.PolicyStopStub(channel)
            episode = pb.Episode(episode_id="e", length=len(obs),
                                 observations=obs.ravel().tolist(), actions=act.ravel().tolist())
            _, call = stub.ScoreEpisodes.with_call(
                pb.ScoreEpisodesRequest(detector=mb.RUNMAX, episodes=[episode]), timeout=30)
            assert ("policystop-replica", "replica-7") in tuple(call.initial_metadata())
    finally:
        server.stop()
    assert "replica=replica-7" in server.log() and "device=cpu" in server.log()

"""Security end to end (SECURITY.md): the bearer token on every RPC but health, TLS and mutual TLS
with certificates made at test time (openssl CLI), per-connection stream limits, bundles confined
to the models directory, and no observation values in the info-level log."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from tests.fixtures import make_bundles as mb
from tests.servers import SERVER_BIN, health_status, start_server, torch_library_dir
from policystop.client import (FailClosedCause, PolicyStopError, SessionOpenError,
                               StopCheckClient)

TOKEN = "s3cret-token-for-tests-0123456789"
SERVING = 1
OPENSSL = shutil.which("openssl")


@pytest.fixture(scope="module")
def small_models(fixtures, tmp_path_factory):
    models_dir = tmp_path_factory.mktemp("security-models")
    shutil.copytree(fixtures.bundle(mb.RUNMAX), models_dir / mb.RUNMAX)
    return models_dir


@pytest.fixture(scope="module")
def token_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("secrets") / "token"
    path.write_text(TOKEN + "\n")
    path.chmod(0o600)
    return path


def run_episode(client, fixtures, episode_id, length=5):
    obs, act = mb.normal_episode(fixtures.statistics, seed=70, length=length)
    with client.open_session(mb.RUNMAX, episode_id) as session:
        return [session.step(o, a) for o, a in zip(obs, act)]


def reflection_services(target, metadata=None, credentials=None):
    channel = (grpc.secure_channel(target, credentials) if credentials
               else grpc.insecure_channel(target))
    with channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        [response] = list(stub.ServerReflectionInfo(iter([request]), timeout=5,
                                                    metadata=metadata))
    return {s.name for s in response.list_services_response.service}


# ----------------------------------------------------------------------------------------------
# Bearer token
# ----------------------------------------------------------------------------------------------

MAX_STREAMS = 2


@pytest.fixture(scope="module")
def token_server(small_models, server_logs, token_file):
    process = start_server(small_models, server_logs, "token", "--auth-token-file",
                           str(token_file), "--max-concurrent-streams", str(MAX_STREAMS))
    yield process
    process.stop()


BAD_TOKENS = {
    "missing": None,
    "wrong": "Bearer not-the-token-at-all-00000",
    "prefix": f"Bearer {TOKEN[:-1]}",
    "not_bearer": f"Basic {TOKEN}",
    "bare": TOKEN,
}


def bad_metadata(case: str):
    value = BAD_TOKENS[case]
    return None if value is None else (("authorization", value),)


@pytest.mark.parametrize("case", BAD_TOKENS)
def test_every_rpc_but_health_needs_the_token(token_server, fixtures, episode_id, case):
    target = token_server.target
    with StopCheckClient(target, step_deadline_s=5.0, metadata=bad_metadata(case)) as client:
        for call in (client.list_detectors, lambda: client.get_detector(mb.RUNMAX),
                     lambda: client.score_episodes(
                         mb.RUNMAX, [mb.normal_episode(fixtures.statistics, 71, 3)])):
            with pytest.raises(PolicyStopError) as raised:
                call()
            assert raised.value.code == grpc.StatusCode.UNAUTHENTICATED, raised.value
        with pytest.raises(SessionOpenError) as raised:
            client.open_session(mb.RUNMAX, episode_id)
        assert raised.value.code == grpc.StatusCode.UNAUTHENTICATED
    with pytest.raises(grpc.RpcError) as raised:
        reflection_services(target, metadata=bad_metadata(case))
    assert raised.value.code() == grpc.StatusCode.UNAUTHENTICATED
    # Health needs no token (load balancers, grpc_health_probe).
    assert health_status(target, "") == SERVING
    assert health_status(target, f"policystop.detector.{mb.RUNMAX}") == SERVING


def test_the_right_token_opens_everything(token_server, fixtures, episode_id):
    with StopCheckClient(token_server.target, step_deadline_s=5.0, token=TOKEN) as client:
        assert [d.name for d in client.list_detectors()] == [mb.RUNMAX]
        decisions = run_episode(client, fixtures, episode_id)
        assert all(d.accepted and not d.fail_closed for d in decisions)
    assert "policystop.v1.PolicyStop" in reflection_services(
        token_server.target, metadata=(("authorization", f"Bearer {TOKEN}"),))
    metrics = token_server.metrics()
    refused = sum(float(v) for v in re.findall(
        r'^policystop_auth_failures_total\{[^}]*\}\s+(\S+)$', metrics, re.M))
    assert refused >= 1, "refusals are counted"


def test_an_unauthenticated_client_cannot_claim_an_episode_id(token_server, episode_id):
    """The token is checked before the handler: a refused open leaves no trace in the table."""
    with StopCheckClient(token_server.target, step_deadline_s=5.0) as anonymous:
        with pytest.raises(SessionOpenError):
            anonymous.open_session(mb.RUNMAX, episode_id)
    with StopCheckClient(token_server.target, step_deadline_s=5.0, token=TOKEN) as client:
        client.open_session(mb.RUNMAX, episode_id).close()


def server_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("POLICYSTOP_")}
    env["LD_LIBRARY_PATH"] = torch_library_dir()
    return env


@pytest.mark.parametrize("content, message", [
    ("tiny-7Qx\n", "at least 16"),
    ("has spaces 9Zqw in the token\n", "visible ASCII"),
    (None, "cannot read the auth token file"),
], ids=["too_short", "spaces", "missing"])
def test_a_bad_token_file_stops_the_server_from_starting(small_models, tmp_path, content,
                                                         message):
    path = tmp_path / "token"
    if content is not None:
        path.write_text(content)
    result = subprocess.run(
        [str(SERVER_BIN), "--models-dir", str(small_models), "--listen", "127.0.0.1:0",
         "--metrics-listen", "off", "--auth-token-file", str(path)],
        capture_output=True, text=True, timeout=60, env=server_env(), stdin=subprocess.DEVNULL)
    assert result.returncode != 0
    assert message in result.stderr + result.stdout
    for secret_part in ("7Qx", "9Zqw"):
        assert secret_part not in result.stderr + result.stdout, "the token is never echoed"


# ----------------------------------------------------------------------------------------------
# Per-connection stream limit
# ----------------------------------------------------------------------------------------------

def test_streams_per_connection_are_bounded(token_server, fixtures, episode_id):
    """SETTINGS_MAX_CONCURRENT_STREAMS: one connection holds at most MAX_STREAMS streams; a
    further stream on it waits for a free one, while another connection is not affected."""
    obs, act = mb.normal_episode(fixtures.statistics, seed=72, length=2)
    # A subchannel pool of its own: one client, one TCP connection (grpc shares them otherwise).
    own_connection = [("grpc.use_local_subchannel_pool", 1)]
    with StopCheckClient(token_server.target, step_deadline_s=5.0, token=TOKEN,
                         open_deadline_s=3.0, channel_options=own_connection) as client:
        held = [client.open_session(mb.RUNMAX, f"{episode_id}-{i}") for i in range(MAX_STREAMS)]
        started = time.monotonic()
        with pytest.raises(SessionOpenError) as raised:
            client.open_session(mb.RUNMAX, f"{episode_id}-extra")
        assert raised.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert time.monotonic() - started >= 3.0
        with StopCheckClient(token_server.target, step_deadline_s=5.0, token=TOKEN,
                             channel_options=own_connection) as other:
            with other.open_session(mb.RUNMAX, f"{episode_id}-other") as session:
                assert session.step(obs[0], act[0]).accepted
        for session in held:
            assert session.step(obs[0], act[0]).accepted
        held[0].close()
        # A stream is free again: the same connection opens the next session.
        with client.open_session(mb.RUNMAX, f"{episode_id}-after") as session:
            assert session.step(obs[0], act[0]).accepted
        held[1].close()


# ----------------------------------------------------------------------------------------------
# TLS and mutual TLS, certificates made at test time
# ----------------------------------------------------------------------------------------------

def openssl(*args: str, cwd: Path) -> None:
    subprocess.run([OPENSSL, *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_ca(directory: Path, name: str) -> None:
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
            "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2",
            "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=directory)


def make_leaf(directory: Path, name: str, ca: str, extensions: str) -> None:
    (directory / f"{name}.ext").write_text(extensions)
    openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}",
            cwd=directory)
    openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext",
            cwd=directory)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A CA, a server certificate for 127.0.0.1/localhost, a client certificate, and a rogue CA
    with a client certificate of its own."""
    assert OPENSSL, "the openssl command line tool is needed to make test certificates"
    directory = tmp_path_factory.mktemp("pki")
    make_ca(directory, "ca")
    make_ca(directory, "rogue-ca")
    make_leaf(directory, "server", "ca", "basicConstraints=CA:FALSE\n"
              "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n")
    make_leaf(directory, "robot7", "ca", "basicConstraints=CA:FALSE\nextendedKeyUsage=clientAuth\n")
    make_leaf(directory, "intruder", "rogue-ca",
              "basicConstraints=CA:FALSE\nextendedKeyUsage=clientAuth\n")
    return directory


def credentials(pki: Path, client: str | None = None, ca: str = "ca"):
    key = (pki / f"{client}.key").read_bytes() if client else None
    chain = (pki / f"{client}.pem").read_bytes() if client else None
    return grpc.ssl_channel_credentials((pki / f"{ca}.pem").read_bytes(), key, chain)


@pytest.fixture(scope="module")
def tls_server(small_models, server_logs, pki, token_file):
    process = start_server(small_models, server_logs, "tls", "--tls-cert", str(pki / "server.pem"),
                           "--tls-key", str(pki / "server.key"), "--auth-token-file",
                           str(token_file), credentials=credentials(pki))
    yield process
    process.stop()


@pytest.fixture(scope="module")
def mtls_server(small_models, server_logs, pki):
    process = start_server(small_models, server_logs, "mtls", "--tls-cert", str(pki / "server.pem"),
                           "--tls-key", str(pki / "server.key"), "--tls-client-ca",
                           str(pki / "ca.pem"), credentials=credentials(pki, "robot7"))
    yield process
    process.stop()


def test_tls_serves_a_client_that_trusts_the_ca(tls_server, fixtures, pki, episode_id):
    with StopCheckClient(tls_server.target, step_deadline_s=5.0, token=TOKEN,
                         root_certificates=pki / "ca.pem") as client:
        decisions = run_episode(client, fixtures, episode_id)
    expected = mb.reference_scores(fixtures.bundle(mb.RUNMAX),
                                   *mb.normal_episode(fixtures.statistics, seed=70, length=5))
    np.testing.assert_allclose([d.score for d in decisions], expected, rtol=1e-5, atol=1e-5)
    assert "tls=true" in tls_server.log()


def test_tls_still_needs_the_token(tls_server, pki, episode_id):
    with StopCheckClient(tls_server.target, step_deadline_s=5.0,
                         root_certificates=pki / "ca.pem") as client:
        with pytest.raises(SessionOpenError) as raised:
            client.open_session(mb.RUNMAX, episode_id)
    assert raised.value.code == grpc.StatusCode.UNAUTHENTICATED


@pytest.mark.parametrize("how", ["plaintext", "untrusted_server_certificate"])
def test_tls_refuses_plaintext_and_unverified_channels(tls_server, pki, episode_id, how):
    kwargs = {"root_certificates": pki / "rogue-ca.pem"} if how != "plaintext" else {}
    with StopCheckClient(tls_server.target, step_deadline_s=5.0, token=TOKEN,
                         open_deadline_s=5.0, **kwargs) as client:
        with pytest.raises(SessionOpenError) as raised:
            client.open_session(mb.RUNMAX, episode_id)
    assert raised.value.code == grpc.StatusCode.UNAVAILABLE


def test_mutual_tls_serves_a_client_with_a_certificate_of_the_ca(mtls_server, fixtures, pki,
                                                                 episode_id):
    with StopCheckClient(mtls_server.target, step_deadline_s=5.0, root_certificates=pki / "ca.pem",
                         certificate_chain=pki / "robot7.pem",
                         private_key=pki / "robot7.key") as client:
        assert all(d.accepted for d in run_episode(client, fixtures, episode_id))
    assert "mutual_tls=true" in mtls_server.log()


@pytest.mark.parametrize("client_cert", [None, "intruder"])
def test_mutual_tls_refuses_clients_without_a_certificate_of_the_ca(mtls_server, pki, episode_id,
                                                                    client_cert):
    kwargs = {}
    if client_cert:
        kwargs = {"certificate_chain": pki / f"{client_cert}.pem",
                  "private_key": pki / f"{client_cert}.key"}
    with StopCheckClient(mtls_server.target, step_deadline_s=5.0, root_certificates=pki / "ca.pem",
                         **kwargs) as client:
        with pytest.raises(SessionOpenError) as raised:
            client.open_session(mb.RUNMAX, episode_id)
        assert raised.value.code == grpc.StatusCode.UNAVAILABLE
        with pytest.raises(PolicyStopError):
            client.list_detectors()


# ----------------------------------------------------------------------------------------------
# Bundles only from the models directory
# ----------------------------------------------------------------------------------------------

def test_a_symlink_leaving_the_models_dir_is_refused(fixtures, server_logs, tmp_path):
    outside = tmp_path / "outside"
    shutil.copytree(fixtures.bundle(mb.RUNMAX), outside / "valid-bundle")
    models_dir = tmp_path / "models"
    shutil.copytree(fixtures.bundle(mb.INST), models_dir / mb.INST)
    (models_dir / "escapee").symlink_to(outside / "valid-bundle")
    # A symlink that stays inside is fine (e.g. `current -> v3`).
    (models_dir / "alias").symlink_to(models_dir / mb.INST)
    server = start_server(models_dir, server_logs, "symlinks")
    try:
        with pytest.raises(grpc.RpcError) as raised:
            health_status(server.target, "policystop.detector.escapee")
        assert raised.value.code() == grpc.StatusCode.NOT_FOUND
        assert health_status(server.target, "policystop.detector.alias") == SERVING
        lines = [line for line in server.log().splitlines()
                 if "escapee" in line and "refused" in line]
        assert lines and "outside" in lines[0], lines
    finally:
        server.stop()


# ----------------------------------------------------------------------------------------------
# No observation values in the info-level log
# ----------------------------------------------------------------------------------------------

PLANTED = (7391.25, -4242.625, 31337.5)


def test_observation_values_never_reach_the_info_log(fixtures, server_logs, small_models,
                                                     episode_id):
    server = start_server(small_models, server_logs, "planted")   # RUST_LOG=info
    try:
        obs, act = mb.normal_episode(fixtures.statistics, seed=73, length=6)
        obs[:, 0], act[:, 1] = PLANTED[0], PLANTED[1]
        with StopCheckClient(server.target, step_deadline_s=5.0) as client:
            with client.open_session(mb.RUNMAX, episode_id, labels={"robot": "r7"}) as session:
                session.step(obs[0], act[0])
                bad = obs[1].copy()
                bad[3] = np.nan
                session.step(bad, act[1])                    # rejected: NON_FINITE_INPUT
                session.step(obs[1][:-1], act[1])            # rejected: INVALID_SHAPE
                session.step(obs[1], act[1], index=7)        # rejected: STEP_OUT_OF_ORDER
                session.step(obs[1], act[1])
            client.score_episodes(mb.RUNMAX, [(obs, act)])
            broken = obs.copy()
            broken[2, 1] = np.inf
            with pytest.raises(PolicyStopError):
                client.score_episodes(mb.RUNMAX, [(broken, act)])
            with client.open_session(mb.RUNMAX, episode_id + "-big") as session:
                # An oversized step ends the stream (RESOURCE_EXHAUSTED) and is logged as such.
                d = session.step(np.full(20_000, PLANTED[2], np.float32), act[0])
                assert d.fail_closed and d.fail_closed_cause == FailClosedCause.RPC_ERROR
        time.sleep(0.2)
    finally:
        server.stop()
    log = server.log()
    assert "session opened" in log and "r7" in log, "premise: the run was logged at info"
    for value in PLANTED:
        for text in {f"{value}", f"{value:g}", f"{value:.1f}", str(int(value))}:
            assert text not in log, f"observation value {text} in the log"

"""End-to-end fixtures: real TorchScript bundles and the real policystop-server binary.

The binary is `$POLICYSTOP_SERVER_BIN` or target/release/policystop-server. Each server runs on free
loopback ports with its log in a file; a failing test gets the log tails of the servers it used
attached to its report.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

REPO = Path(__file__).resolve().parent.parent
TESTS_DIR = Path(__file__).resolve().parent
# Tests import `make_bundles` and this module's constants by name, whatever pytest's import mode.
sys.path[:0] = [str(TESTS_DIR / "fixtures"), str(TESTS_DIR)]

import make_bundles  # noqa: E402  (needs the sys.path entry above)

from policystop.client import StopCheckClient  # noqa: E402

SERVER_BIN = Path(os.environ.get("POLICYSTOP_SERVER_BIN",
                                 REPO / "target" / "release" / "policystop-server"))
SERVING_TIMEOUT_S = 60.0
# Small, so that "oversized" messages are cheap to build; every ordinary request stays far below.
MAX_MESSAGE_BYTES = 64 * 1024
# Generous: functional tests must not fail closed because two shared cores are busy.
FUNCTIONAL_STEP_DEADLINE_S = 5.0
SERVING = health_pb2.HealthCheckResponse.SERVING


def torch_library_dir() -> str:
    """torch/lib of this environment: the server binary links libtorch from the torch wheel."""
    import torch  # imported here: only the server start needs it, and it is slow to import

    return str(Path(torch.__file__).resolve().parent / "lib")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def health_status(target: str, service: str = "", timeout_s: float = 2.0,
                  credentials: grpc.ChannelCredentials | None = None) -> int:
    """The health status of `service`; raises grpc.RpcError (e.g. NOT_FOUND) as the server does.

    `credentials` make the channel TLS (for servers started with --tls-cert)."""
    channel = (grpc.secure_channel(target, credentials) if credentials is not None
               else grpc.insecure_channel(target))
    with channel:
        response = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service=service), timeout=timeout_s)
    return response.status


@dataclasses.dataclass
class ServerProcess:
    name: str
    target: str
    metrics_url: str
    process: subprocess.Popen
    log_path: Path
    args: list[str]

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def metrics(self) -> str:
        with urllib.request.urlopen(self.metrics_url, timeout=5) as response:
            return response.read().decode()

    def signal(self, signum: int) -> None:
        self.process.send_signal(signum)

    def thread_states(self) -> set[str]:
        """The kernel's one-letter states of all the process's threads (R, S, T = stopped, ...)."""
        states = set()
        for stat in Path(f"/proc/{self.process.pid}/task").glob("*/stat"):
            try:
                text = stat.read_text()
            except FileNotFoundError:   # the thread ended meanwhile
                continue
            states.add(text[text.rindex(")") + 2])   # the name in parentheses may hold spaces
        return states

    def freeze(self, timeout_s: float = 5.0) -> None:
        """SIGSTOP, returning once the kernel has really stopped it (kill() only queues the
        signal: a server thread running on another core may still answer a step before)."""
        self.process.send_signal(signal.SIGSTOP)
        deadline = time.monotonic() + timeout_s
        while self.thread_states() != {"T"}:
            if time.monotonic() > deadline:
                raise TimeoutError(f"server {self.name} did not stop within {timeout_s} s")
            time.sleep(0.001)

    def thaw(self) -> None:
        self.process.send_signal(signal.SIGCONT)

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (graceful shutdown), then SIGKILL if it does not exit in time."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGCONT)  # in case a test left it stopped
            self.process.terminate()
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout_s)
        return self.process.returncode


_RUNNING: list[ServerProcess] = []


def start_server(models_dir: Path, log_dir: Path, name: str, *extra_args: str,
                 port: int | None = None,
                 credentials: grpc.ChannelCredentials | None = None) -> ServerProcess:
    """Starts the binary and waits (bounded) until grpc health says SERVING for the server.

    `port` reuses a given gRPC port (a restart); `credentials` are those the health probe needs
    when the server speaks TLS."""
    if not SERVER_BIN.exists():
        pytest.fail(f"server binary {SERVER_BIN} not found: build it with cargo build --release "
                    "or set POLICYSTOP_SERVER_BIN", pytrace=False)
    port, metrics_port = port or free_port(), free_port()
    args = [str(SERVER_BIN), "--models-dir", str(models_dir), "--listen", f"127.0.0.1:{port}",
            "--metrics-listen", f"127.0.0.1:{metrics_port}",
            "--max-message-bytes", str(MAX_MESSAGE_BYTES), *extra_args]
    # Hermetic: no POLICYSTOP_* setting of the caller's environment reaches the server.
    env = {k: v for k, v in os.environ.items() if not k.startswith("POLICYSTOP_")}
    env["LD_LIBRARY_PATH"] = os.pathsep.join(
        p for p in (torch_library_dir(), env.get("LD_LIBRARY_PATH", "")) if p)
    env.setdefault("RUST_LOG", "info")
    log_path = log_dir / f"{name}.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env,
                                   stdin=subprocess.DEVNULL)
    server = ServerProcess(name, f"127.0.0.1:{port}", f"http://127.0.0.1:{metrics_port}/metrics",
                           process, log_path, args)
    _RUNNING.append(server)
    deadline = time.monotonic() + SERVING_TIMEOUT_S
    while True:
        if process.poll() is not None:
            pytest.fail(f"server {name} exited with {process.returncode} before SERVING:\n"
                        f"{server.log()[-4000:]}", pytrace=False)
        try:
            if health_status(server.target, "", timeout_s=1.0, credentials=credentials) == SERVING:
                return server
        except grpc.RpcError:
            pass  # not listening yet, or NOT_SERVING while loading
        if time.monotonic() > deadline:
            server.stop()
            pytest.fail(f"server {name} not SERVING after {SERVING_TIMEOUT_S} s:\n"
                        f"{server.log()[-4000:]}", pytrace=False)
        time.sleep(0.1)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.failed:
        for server in _RUNNING:
            report.sections.append((f"server log: {server.name} (last 3000 chars)",
                                    server.log()[-3000:]))


# --------------------------------------------------------------------------------------------
# Bundles
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def fixtures(tmp_path_factory) -> make_bundles.FixtureSet:
    """The serving fixture bundles plus the corrupt ones, in one models directory."""
    models_dir = tmp_path_factory.mktemp("models")
    fixture_set = make_bundles.make_fixture_bundles(models_dir)
    make_bundles.make_corrupt_bundles(models_dir)
    return fixture_set


@pytest.fixture(scope="session")
def server_logs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("server-logs")


# --------------------------------------------------------------------------------------------
# Servers
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def server(fixtures, server_logs):
    """The main server: default limits (except the small message limit)."""
    process = start_server(fixtures.models_dir, server_logs, "main")
    yield process
    process.stop()


@pytest.fixture(scope="session")
def limits_server(fixtures, server_logs):
    """Two sessions at most, episodes capped at 5 steps."""
    process = start_server(fixtures.models_dir, server_logs, "limits",
                           "--max-sessions", "2", "--max-episode-steps", "5")
    yield process
    process.stop()


IDLE_TIMEOUT_MS = 400


@pytest.fixture(scope="session")
def idle_server(fixtures, server_logs):
    process = start_server(fixtures.models_dir, server_logs, "idle",
                           "--idle-timeout-ms", str(IDLE_TIMEOUT_MS))
    yield process
    process.stop()


@pytest.fixture
def disposable_server(fixtures, server_logs, request):
    """A server of this test's own, for tests that stop, kill or shut it down."""
    process = start_server(fixtures.models_dir, server_logs, f"disposable-{request.node.name}",
                           "--shutdown-grace-ms", "2000")
    yield process
    process.stop()


# --------------------------------------------------------------------------------------------
# Clients
# --------------------------------------------------------------------------------------------

@pytest.fixture
def client(server):
    with StopCheckClient(server.target, step_deadline_s=FUNCTIONAL_STEP_DEADLINE_S) as c:
        yield c


@pytest.fixture
def episode_id(request) -> str:
    """An episode id unique to the test (ids must be unique among open sessions)."""
    return f"ep-{request.node.name}-{time.monotonic_ns()}"

"""The real policystop-server binary as the end-to-end tests start it.

The binary is `$POLICYSTOP_SERVER_BIN` or target/release/policystop-server, started by the package's
launcher (`policystop.serve.LocalServer`) on free loopback ports with its log in a file. Every
server started here is remembered, so that a failing test gets the log tails of the servers it
used attached to its report (`tests.plugin`).
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2

from policystop.serve import LocalServer, ServerStartError, health_status, torch_library_dir

REPO = Path(__file__).resolve().parent.parent

SERVER_BIN = Path(os.environ.get("POLICYSTOP_SERVER_BIN",
                                 REPO / "target" / "release" / "policystop-server"))
SERVING_TIMEOUT_S = 60.0
# Small, so that "oversized" messages are cheap to build; every ordinary request stays far below.
MAX_MESSAGE_BYTES = 64 * 1024
# Generous: functional tests must not fail closed because two shared cores are busy.
FUNCTIONAL_STEP_DEADLINE_S = 5.0
SERVING = health_pb2.HealthCheckResponse.SERVING
# The idle server's session timeout (tests.plugin's idle_server).
IDLE_TIMEOUT_MS = 400


class ServerProcess(LocalServer):
    """The launcher with the controls only tests need: signals, thread states, freeze and thaw."""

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


RUNNING: list[ServerProcess] = []


def start_server(models_dir: Path, log_dir: Path, name: str, *extra_args: str,
                 port: int | None = None,
                 credentials: grpc.ChannelCredentials | None = None) -> ServerProcess:
    """Starts the binary and waits (bounded) until grpc health says SERVING for the server.

    `port` reuses a given gRPC port (a restart); `credentials` are those the health probe needs
    when the server speaks TLS."""
    if not SERVER_BIN.exists():
        pytest.fail(f"server binary {SERVER_BIN} not found: build it with cargo build --release "
                    "or set POLICYSTOP_SERVER_BIN", pytrace=False)
    server = ServerProcess(models_dir, log_dir / f"{name}.log", binary=SERVER_BIN,
                           extra_args=("--max-message-bytes", str(MAX_MESSAGE_BYTES), *extra_args),
                           port=port, metrics=True, credentials=credentials,
                           start_timeout_s=SERVING_TIMEOUT_S, name=name)
    RUNNING.append(server)
    try:
        return server.start()
    except ServerStartError as error:
        pytest.fail(str(error), pytrace=False)


__all__ = ["FUNCTIONAL_STEP_DEADLINE_S", "IDLE_TIMEOUT_MS", "MAX_MESSAGE_BYTES", "REPO", "SERVER_BIN", "SERVING",
           "ServerProcess", "health_status", "start_server", "torch_library_dir"]

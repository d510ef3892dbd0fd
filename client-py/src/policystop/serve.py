"""Starting the real policystop-server binary from Python, for the pipeline's own stages.

The evaluation and the guarded rollouts talk to a server over gRPC exactly as a robot would; when
the user gives no `--server`, they start one here on a free loopback port and stop it afterwards.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

SERVER_BIN_ENV = "POLICYSTOP_SERVER_BIN"


class ServerStartError(RuntimeError):
    pass


def find_server_binary(explicit: str | os.PathLike | None = None) -> Path:
    """--server-bin, $POLICYSTOP_SERVER_BIN, the repository's release build, or PATH."""
    candidates = [explicit, os.environ.get(SERVER_BIN_ENV),
                  Path(__file__).resolve().parents[3] / "target" / "release" / "policystop-server",
                  shutil.which("policystop-server")]
    for candidate in candidates:
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    raise ServerStartError("policystop-server binary not found: build it (./scripts/main.sh does) "
                           f"or pass --server-bin / set {SERVER_BIN_ENV}")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serving(target: str, service: str = "", timeout_s: float = 1.0) -> bool:
    try:
        with grpc.insecure_channel(target) as channel:
            status = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout_s).status
        return status == health_pb2.HealthCheckResponse.SERVING
    except grpc.RpcError:
        return False


class LocalServer:
    """A policystop-server process on loopback, SERVING when the context is entered."""

    def __init__(self, models_dir: str | os.PathLike, log_path: str | os.PathLike, *,
                 binary: str | os.PathLike | None = None, extra_args: tuple[str, ...] = (),
                 start_timeout_s: float = 120.0):
        self.binary = find_server_binary(binary)
        self.models_dir = Path(models_dir)
        self.log_path = Path(log_path)
        self.extra_args = extra_args
        self.start_timeout_s = start_timeout_s
        self.target = f"127.0.0.1:{free_port()}"
        self.process: subprocess.Popen | None = None

    def __enter__(self) -> LocalServer:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        args = [str(self.binary), "--models-dir", str(self.models_dir), "--listen", self.target,
                "--metrics-listen", "off", *self.extra_args]
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + self.start_timeout_s
        while not serving(self.target):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.__exit__(None, None, None)
                tail = self.log_path.read_text(errors="replace")[-3000:]
                raise ServerStartError(f"server on {self.models_dir} not SERVING:\n{tail}")
            time.sleep(0.2)
        return self

    def __exit__(self, *exc) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)

"""Starting the real policystop-server binary from Python: the one launcher.

The pipeline's own stages (evaluation, guarded rollouts), the end-to-end tests, the soak and the
serving benchmark all talk to a server over gRPC exactly as a robot would; when they need one of
their own they start it here, on loopback, and stop it afterwards.

The server reads `POLICYSTOP_*` variables as configuration, so none of the caller's reaches it:
a launched server is configured by its command line alone. It links libtorch; the lib directory
of this environment's torch goes first on LD_LIBRARY_PATH so that the binary finds the libtorch it
was built against (found without importing torch, which is slow to import and optional for a
client-only install).
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

SERVER_BIN_ENV = "POLICYSTOP_SERVER_BIN"
SERVING = health_pb2.HealthCheckResponse.SERVING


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


def torch_library_dir() -> str | None:
    """torch/lib of this environment, or None where torch is not installed."""
    spec = importlib.util.find_spec("torch")
    if spec is None or spec.origin is None:
        return None
    return str(Path(spec.origin).resolve().parent / "lib")


def server_environment(overrides: Mapping[str, str] | None = None) -> dict[str, str]:
    """The caller's environment without POLICYSTOP_*, with torch's libraries first, RUST_LOG=info
    unless set, then `overrides`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("POLICYSTOP_")}
    env["LD_LIBRARY_PATH"] = os.pathsep.join(
        p for p in (torch_library_dir(), env.get("LD_LIBRARY_PATH", "")) if p)
    env.setdefault("RUST_LOG", "info")
    env.update(overrides or {})
    return env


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


class LocalServer:
    """A policystop-server process on loopback, SERVING once `start()` returns (or the context is
    entered).

    `port` fixes the gRPC port (a restart on the same address); by default a free one is taken.
    `metrics` serves Prometheus metrics on a free port (off by default). `credentials` are what
    the health probe needs when `extra_args` make the server speak TLS. `env` is set over the
    cleaned environment (e.g. RUST_LOG)."""

    def __init__(self, models_dir: str | os.PathLike, log_path: str | os.PathLike, *,
                 binary: str | os.PathLike | None = None, extra_args: Sequence[str] = (),
                 port: int | None = None, metrics: bool = False,
                 credentials: grpc.ChannelCredentials | None = None,
                 env: Mapping[str, str] | None = None, start_timeout_s: float = 120.0,
                 name: str | None = None):
        self.binary = find_server_binary(binary)
        self.models_dir = Path(models_dir)
        self.log_path = Path(log_path)
        self.name = name
        self.credentials = credentials
        self.env = env
        self.start_timeout_s = start_timeout_s
        self.port = port or free_port()
        self.target = f"127.0.0.1:{self.port}"
        self.metrics_port = free_port() if metrics else None
        self.metrics_url = (f"http://127.0.0.1:{self.metrics_port}/metrics" if metrics else None)
        self.args = [str(self.binary), "--models-dir", str(self.models_dir),
                     "--listen", self.target,
                     "--metrics-listen", f"127.0.0.1:{self.metrics_port}" if metrics else "off",
                     *extra_args]
        self.process: subprocess.Popen | None = None

    def start(self) -> LocalServer:
        """Starts the binary and waits, at most `start_timeout_s`, for health to say SERVING;
        raises ServerStartError with the log's tail when it exits or times out first."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(self.args, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL,
                                            env=server_environment(self.env))
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            if self.process.poll() is not None:
                raise ServerStartError(
                    f"{self} exited with {self.process.returncode} before SERVING "
                    f"(log {self.log_path}):\n{self.log_tail()}")
            try:
                if health_status(self.target, "", timeout_s=1.0,
                                 credentials=self.credentials) == SERVING:
                    return self
            except grpc.RpcError:
                pass  # not listening yet, or NOT_SERVING while loading
            if time.monotonic() > deadline:
                self.stop()
                raise ServerStartError(
                    f"{self} not SERVING after {self.start_timeout_s:g} s "
                    f"(log {self.log_path}):\n{self.log_tail()}")
            time.sleep(0.1)

    def __str__(self) -> str:
        return f"server {self.name}" if self.name else f"server on {self.models_dir}"

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def log_tail(self, n: int = 4000) -> str:
        """The last `n` characters of the log."""
        return self.log()[-n:]

    def metrics(self, timeout_s: float = 5.0) -> str:
        """The Prometheus text of the metrics endpoint (servers started with `metrics=True`)."""
        if self.metrics_url is None:
            raise RuntimeError(f"{self} was started with metrics off")
        with urllib.request.urlopen(self.metrics_url, timeout=timeout_s) as response:
            return response.read().decode()

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (graceful shutdown), then SIGKILL if it does not exit in time; the exit status.

        SIGCONT first: a stopped process would not act on SIGTERM."""
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGCONT)
            self.process.terminate()
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout_s)
        return self.process.returncode

    def __enter__(self) -> LocalServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

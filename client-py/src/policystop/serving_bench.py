"""Serving benchmark baselines and the one-command benchmark driver (issue 7, BENCHMARKS.md).

Baselines, on the same bundles the Rust server serves:

- ``inprocess``: the TorchScript module scored in-process from Python at every step, calling
  ``score_last`` on the growing prefix (what the original study's controller did).
- ``grpcio-server``: a plain Python grpcio server implementing the same proto's StopCheck (and
  GetDetector) around the module — what a team would write first. The Rust load generator drives it
  exactly as it drives the Rust server.
- ``prefix-loop``: batch scoring as a Python loop that scores each prefix separately.

``run-all`` starts the servers, runs the load generator and the baselines for every bundle of a
models directory, writes ``results.json`` and rewrites the results section of BENCHMARKS.md.

    python -m policystop.serving_bench run-all --models bench/out/models --out bench/out/results
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent import futures
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[3]


# --------------------------------------------------------------------------------------------
# Shared: the load generator's episode values, bundles, aggregation
# --------------------------------------------------------------------------------------------

class Values:
    """The load generator's splitmix64 stream (loadgen/src/main.rs `Values`): same episodes."""

    def __init__(self, seed: int):
        self.state = seed & 0xFFFFFFFFFFFFFFFF

    def vec(self, n: int) -> np.ndarray:
        out = np.empty(n, dtype=np.float32)
        mask = 0xFFFFFFFFFFFFFFFF
        for i in range(n):
            self.state = (self.state + 0x9E3779B97F4A7C15) & mask
            z = self.state
            z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
            z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
            z ^= z >> 31
            out[i] = np.float32((z >> 40) / float(1 << 24) * 2.0 - 1.0)
        return out


def episode(values: Values, steps: int, obs_dim: int, act_dim: int) -> tuple[np.ndarray, np.ndarray]:
    obs, act = [], []
    for _ in range(steps):
        obs.append(values.vec(obs_dim))
        act.append(values.vec(act_dim))
    return np.stack(obs), np.stack(act)


def random_episode(rng: np.random.Generator, steps: int, obs_dim: int,
                   act_dim: int) -> tuple[np.ndarray, np.ndarray]:
    return (rng.uniform(-1, 1, (steps, obs_dim)).astype(np.float32),
            rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32))


def quantiles_us(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e6
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "p999": float(np.percentile(a, 99.9)),
            "max": float(a.max()), "mean": float(a.mean())}


def load(bundle: Path, threads: int):
    import torch

    from policystop.bundle import load_bundle

    torch.set_num_threads(threads)
    torch.set_grad_enabled(False)
    return load_bundle(bundle)


# --------------------------------------------------------------------------------------------
# (a) in-process score_last at every step
# --------------------------------------------------------------------------------------------

def inprocess(bundle: Path, episodes: int, steps: int, threads: int, max_seconds: float,
              seed: int = 1, stream: bool = False) -> dict:
    """Per-step cost of `score_last` on the growing prefix, called from Python (numpy → tensor
    included, as a controller would), with the server's aggregation and threshold test. With
    `stream`, of `score_step` on the last W steps with the carried state instead (modules with
    `stream_spec()` only): what the server calls for them."""
    import torch

    module, manifest = load(bundle, threads)
    rng = np.random.default_rng(seed)
    thresholds = manifest.calibration.thresholds if manifest.calibration else [float("inf")] * steps
    samples: list[float] = []
    window, state_size = module.stream_spec() if stream else (0, 0)

    def newest(obs: np.ndarray, act: np.ndarray, t: int, state):
        if not stream:
            return module.score_last(torch.from_numpy(obs[None, :t + 1]),
                                     torch.from_numpy(act[None, :t + 1]),
                                     torch.tensor([t + 1], dtype=torch.int64)), state
        rows = np.arange(t + 1 - window, t + 1).clip(0)  # rows before step 0: any values
        return module.score_step(state, torch.from_numpy(obs[None, rows]),
                                 torch.from_numpy(act[None, rows]),
                                 torch.tensor([t + 1], dtype=torch.int64))

    def run_episode(record: bool) -> None:
        obs, act = random_episode(rng, steps, manifest.obs_dim, manifest.act_dim)
        aggregate, state = None, torch.zeros(1, state_size)
        for t in range(steps):
            started = time.perf_counter()
            with torch.no_grad():
                scores, state = newest(obs, act, t, state)
                raw = float(scores[0])
            aggregate = raw if aggregate is None or manifest.aggregation == "instantaneous" \
                else max(aggregate, raw)
            _stop = aggregate > thresholds[t]
            if record:
                samples.append(time.perf_counter() - started)

    run_episode(record=False)  # warm-up (profiling executor, allocator)
    deadline = time.monotonic() + max_seconds
    done = 0
    while done < episodes and time.monotonic() < deadline:
        run_episode(record=True)
        done += 1
    return {"mode": "inprocess_stream" if stream else "inprocess", "bundle": bundle.name,
            "threads": threads, "episodes": done,
            "steps": len(samples), "latency_us": quantiles_us(samples),
            "steps_per_s": len(samples) / sum(samples)}


def streams(bundle: Path) -> bool:
    """Whether the bundle's module declares `stream_spec()` (the server then calls `score_step`)."""
    module, _ = load(bundle, 1)
    return hasattr(module, "stream_spec")


# --------------------------------------------------------------------------------------------
# (c) per-prefix Python loop vs batch scoring
# --------------------------------------------------------------------------------------------

def prefix_loop(bundle: Path, episodes: int, steps: int, threads: int, max_seconds: float,
                seed: int = 2) -> dict:
    """Scores every prefix of a test set one `score_last` call at a time (bounded by time: the
    rate is measured on as many episodes as fit). Also times one batched `forward` per episode
    in Python, for reference."""
    import torch

    module, manifest = load(bundle, threads)
    rng = np.random.default_rng(seed)
    test = [random_episode(rng, steps, manifest.obs_dim, manifest.act_dim) for _ in range(episodes)]
    with torch.no_grad():
        module.score_last(torch.from_numpy(test[0][0][None]), torch.from_numpy(test[0][1][None]),
                          torch.tensor([steps]))
        started, deadline, prefixes = time.perf_counter(), time.monotonic() + max_seconds, 0
        for obs, act in test:
            for t in range(steps):
                module.score_last(torch.from_numpy(obs[None, :t + 1]),
                                  torch.from_numpy(act[None, :t + 1]),
                                  torch.tensor([t + 1], dtype=torch.int64))
                prefixes += 1
            if time.monotonic() > deadline:
                break
        loop_s = time.perf_counter() - started
        started, deadline, forward_prefixes = time.perf_counter(), time.monotonic() + max_seconds, 0
        for obs, act in test:
            module(torch.from_numpy(obs[None]), torch.from_numpy(act[None]), torch.tensor([steps]))
            forward_prefixes += steps
            if time.monotonic() > deadline:
                break
        forward_s = time.perf_counter() - started
    return {"mode": "prefix_loop", "bundle": bundle.name, "threads": threads,
            "prefix_scores": prefixes, "elapsed_s": loop_s,
            "prefix_scores_per_s": prefixes / loop_s,
            "forward_prefix_scores": forward_prefixes,
            "forward_prefix_scores_per_s": forward_prefixes / forward_s}


# --------------------------------------------------------------------------------------------
# (b) a plain Python grpcio server
# --------------------------------------------------------------------------------------------

def serve_grpcio(models: Path, listen: str, threads: int, max_workers: int) -> None:
    """StopCheck and GetDetector for every bundle of `models`, the straightforward way: one
    thread per stream, the growing prefix scored with `score_last` at every step."""
    import grpc
    import torch

    from policystop.bundle import load_bundle
    from policystop.v1 import policystop_pb2 as pb
    from policystop.v1 import policystop_pb2_grpc as pb_grpc

    torch.set_num_threads(threads)
    bundles = {}
    for path in sorted(p for p in models.iterdir() if (p / "manifest.json").exists()):
        bundles[path.name] = load_bundle(path)

    def info(name: str) -> pb.DetectorInfo:
        _, m = bundles[name]
        cal = m.calibration
        return pb.DetectorInfo(
            name=name, kind=m.kind, obs_dim=m.obs_dim, act_dim=m.act_dim, max_horizon=m.max_horizon,
            aggregation=(pb.AGGREGATION_RUNNING_MAX if m.aggregation == "running_max"
                         else pb.AGGREGATION_INSTANTANEOUS),
            calibration=pb.Calibration(method=cal.method, alpha=cal.alpha, n_episodes=cal.n_episodes,
                                       source=cal.source, thresholds=cal.thresholds,
                                       n_conformal=cal.n_conformal or 0) if cal else None,
            module_sha256=m.module_sha256, torch_version=m.torch_version,
            schema_version=m.schema_version)

    class Servicer(pb_grpc.PolicyStopServicer):
        def GetDetector(self, request, context):
            if request.name not in bundles:
                context.abort(grpc.StatusCode.NOT_FOUND, f"unknown detector {request.name}")
            return info(request.name)

        def StopCheck(self, request_iterator, context):
            first = next(request_iterator)
            name = first.open.detector
            if name not in bundles:
                context.abort(grpc.StatusCode.NOT_FOUND, f"unknown detector {name}")
            module, m = bundles[name]
            thresholds = m.calibration.thresholds
            yield pb.StopCheckResponse(opened=pb.SessionOpened(
                episode_id=first.open.episode_id, detector=info(name),
                max_episode_steps=m.max_horizon, idle_timeout_ms=10000))
            obs = np.zeros((m.max_horizon, m.obs_dim), np.float32)
            act = np.zeros((m.max_horizon, m.act_dim), np.float32)
            n, aggregate, stopped = 0, None, None
            for request in request_iterator:
                started = time.perf_counter()
                step = request.step
                obs[n] = step.observation
                act[n] = step.action
                n += 1
                with torch.no_grad():
                    raw = float(module.score_last(torch.from_numpy(obs[None, :n]),
                                                  torch.from_numpy(act[None, :n]),
                                                  torch.tensor([n], dtype=torch.int64))[0])
                aggregate = raw if aggregate is None or m.aggregation == "instantaneous" \
                    else max(aggregate, raw)
                if stopped is None and aggregate > thresholds[step.index]:
                    stopped = step.index
                yield pb.StopCheckResponse(decision=pb.StepDecision(
                    index=step.index, score=aggregate, threshold=thresholds[step.index],
                    stop=stopped is not None,
                    reason=pb.STOP_REASON_THRESHOLD_CROSSED if stopped is not None else 0,
                    stop_index=stopped, accepted=True,
                    server_latency_us=max(1, int((time.perf_counter() - started) * 1e6))))

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers),
                         options=[("grpc.max_receive_message_length", 64 << 20)])
    pb_grpc.add_PolicyStopServicer_to_server(Servicer(), server)
    server.add_insecure_port(listen)
    server.start()
    print(f"grpcio server on {listen} with {', '.join(bundles)}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    stop.wait()
    server.stop(1).wait()


# --------------------------------------------------------------------------------------------
# run-all: servers + load generator + baselines -> results.json + BENCHMARKS.md
# --------------------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, process: subprocess.Popen, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"server exited with {process.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"port {port} not listening after {timeout_s} s")


def wait_serving(target: str, timeout_s: float = 180.0) -> None:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with grpc.insecure_channel(target) as channel:
                status = health_pb2_grpc.HealthStub(channel).Check(
                    health_pb2.HealthCheckRequest(service=""), timeout=2).status
            if status == health_pb2.HealthCheckResponse.SERVING:
                return
        except grpc.RpcError:
            pass
        time.sleep(0.3)
    raise TimeoutError(f"{target} not SERVING after {timeout_s} s")


class Bench:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.results: list[dict] = []
        self.loadgen = Path(args.loadgen)
        self.server_bin = Path(args.server_bin)

    def record(self, result: dict) -> dict:
        self.results.append(result)
        (self.out / "results.json").write_text(json.dumps(self.results, indent=1))
        print(json.dumps(result)[:400], flush=True)
        return result

    def start_rust(self, *extra: str) -> tuple[subprocess.Popen, str]:
        port = free_port()
        log = open(self.out / f"rust-server-{port}.log", "wb")
        process = subprocess.Popen(
            [str(self.server_bin), "--models-dir", str(self.args.models), "--listen",
             f"127.0.0.1:{port}", "--metrics-listen", "off", "--max-sessions", "2048", *extra],
            stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "RUST_LOG": "warn"})
        target = f"127.0.0.1:{port}"
        wait_port(port, process)
        wait_serving(target)
        return process, target

    def start_python(self) -> tuple[subprocess.Popen, str]:
        port = free_port()
        log = open(self.out / f"grpcio-server-{port}.log", "wb")
        process = subprocess.Popen(
            [sys.executable, "-m", "policystop.serving_bench", "grpcio-server", "--models",
             str(self.args.models), "--listen", f"127.0.0.1:{port}", "--threads", "1"],
            stdout=log, stderr=subprocess.STDOUT)
        wait_port(port, process)
        return process, f"127.0.0.1:{port}"

    def loadgen_run(self, target: str, pid: int, label: str, *command: str,
                    timeout_s: float = 600) -> dict:
        out = subprocess.run(
            [str(self.loadgen), "--target", f"http://{target}", "--server-pid", str(pid),
             "--label", label, *command], capture_output=True, text=True, timeout=timeout_s)
        if out.returncode != 0:
            return self.record({"mode": "loadgen_failed", "label": label, "command": command,
                                "stderr": out.stderr[-2000:]})
        result = json.loads(out.stdout.strip().splitlines()[-1])
        return self.record(result)

    @staticmethod
    def stop(process: subprocess.Popen) -> None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()

    def run(self) -> None:
        a = self.args
        detectors = sorted(p.name for p in Path(a.models).iterdir() if (p / "manifest.json").exists())
        if a.detectors:
            detectors = [d for d in detectors if d in a.detectors.split(",")]
        steps = str(a.steps)
        # (a) and (c): in-process Python
        for d in detectors:
            self.record(inprocess(Path(a.models) / d, a.inprocess_episodes, a.steps, 1, a.max_seconds))
            if streams(Path(a.models) / d):
                self.record(inprocess(Path(a.models) / d, a.inprocess_episodes, a.steps, 1,
                                      a.max_seconds, stream=True))
            self.record(prefix_loop(Path(a.models) / d, a.test_episodes, a.steps, 1,
                                    a.prefix_loop_seconds))
        # the Rust server, every configuration the report needs
        for config_name, extra in self.server_configs():
            process, target = self.start_rust(*extra)
            try:
                label = f"rust:{config_name}"
                for d in detectors:
                    run = lambda *c: self.loadgen_run(target, process.pid, label, *c)  # noqa: E731
                    run("stop-check", "--detector", d, "--sessions", "1", "--episodes",
                        str(a.single_episodes), "--steps", steps, "--rate-hz", "0",
                        "--max-seconds", str(a.max_seconds))
                    if config_name != "default":
                        run("stop-check", "--detector", d, "--sessions", "64", "--steps", steps,
                            "--rate-hz", "10", "--warmup-episodes", "0",
                            "--max-seconds", str(a.steps / 10 + 15))
                        continue
                    for n in (64, 256):
                        run("stop-check", "--detector", d, "--sessions", str(n), "--steps", steps,
                            "--rate-hz", "10", "--warmup-episodes", "0",
                            "--max-seconds", str(a.steps / 10 + 15))
                    for n in a.saturation_sessions:
                        run("stop-check", "--detector", d, "--sessions", str(n), "--episodes", "50",
                            "--steps", steps, "--rate-hz", "0", "--warmup-episodes", "0",
                            "--max-seconds", str(a.saturation_seconds))
                    run("score-episodes", "--detector", d, "--episodes", str(a.test_episodes),
                        "--steps", steps, "--max-seconds", str(a.max_seconds * 2))
                    run("memory", "--detector", d, "--sessions", "512", "--steps", "1")
                    if d == "mlp_ensemble":  # cheapest module: 512 full episodes stay quick
                        run("memory", "--detector", d, "--sessions", "512", "--steps", steps)
            finally:
                self.stop(process)
        # (b) the Python grpcio server
        process, target = self.start_python()
        try:
            for d in detectors:
                run = lambda *c: self.loadgen_run(target, process.pid, "python-grpcio", *c)  # noqa: E731
                run("stop-check", "--detector", d, "--sessions", "1", "--episodes",
                    str(a.single_episodes), "--steps", steps, "--rate-hz", "0",
                    "--max-seconds", str(a.max_seconds))
                run("stop-check", "--detector", d, "--sessions", "64", "--steps", steps,
                    "--rate-hz", "10", "--warmup-episodes", "0", "--max-seconds", str(a.steps / 10 + 15))
                for n in a.saturation_sessions:
                    run("stop-check", "--detector", d, "--sessions", str(n), "--episodes", "50",
                        "--steps", steps, "--rate-hz", "0", "--warmup-episodes", "0",
                        "--max-seconds", str(a.saturation_seconds))
        finally:
            self.stop(process)
        meta = machine()
        (self.out / "machine.json").write_text(json.dumps(meta, indent=1))
        if a.benchmarks_md:
            write_benchmarks_md(Path(a.benchmarks_md), self.results, meta, a)

    def server_configs(self) -> list[tuple[str, list[str]]]:
        configs = [("default", [])]
        for spec in self.args.variant or []:
            name, _, flags = spec.partition("=")
            configs.append((name, flags.split()))
        return configs


def machine() -> dict:
    cpu = ""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    return {"nproc": os.cpu_count(), "cpu_model": cpu, "uptime": subprocess.run(
        ["uptime"], capture_output=True, text=True).stdout.strip(),
        "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


# --------------------------------------------------------------------------------------------
# BENCHMARKS.md
# --------------------------------------------------------------------------------------------

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def _find(results, **match):
    for r in results:
        if all(r.get(k) == v for k, v in match.items()):
            return r
    return None


def _fmt(x, digits=0):
    if x is None:
        return "–"
    return f"{x:,.{digits}f}"


def write_benchmarks_md(path: Path, results: list[dict], meta: dict, args) -> None:
    detectors = sorted({r["bundle"] for r in results if r.get("mode") == "inprocess"})
    lines = [BEGIN, "",
             f"Generated {meta['date']} by `./scripts/bench.sh` on {meta['nproc']} × "
             f"{meta['cpu_model']}; load at the end: `{meta['uptime']}` (the machine is shared, "
             "so absolute numbers are noisy). Rust server: default flags (2 inference workers, "
             "1 intra-op thread). Python baselines: torch with 1 thread. Episodes of "
             f"{args.steps} steps; latencies are client-observed (send → decision) in µs.", ""]
    # target 1: single session
    lines += ["### One session, as fast as possible (target: served p50 ≤ 1.2 × in-process)", "",
              "| detector | in-process Python score_last p50 | Rust served p50 / p99 | ratio p50 | "
              "server-side p50 | Python grpcio served p50 / p99 | met | in-process Python "
              "score_step p50 (streaming modules) |",
              "|---|---|---|---|---|---|---|---|"]
    for d in detectors:
        ip = _find(results, mode="inprocess", bundle=d)
        stream = _find(results, mode="inprocess_stream", bundle=d)
        rs = _find(results, mode="stop_check", detector=d, sessions=1, label="rust:default")
        py = _find(results, mode="stop_check", detector=d, sessions=1, label="python-grpcio")
        ratio = (rs["latency_us"]["p50"] / ip["latency_us"]["p50"]) if rs and ip and rs.get("latency_us") else None
        lines.append(
            f"| {d} | {_fmt(ip and ip['latency_us']['p50'])} | "
            f"{_fmt(rs and rs['latency_us'] and rs['latency_us']['p50'])} / "
            f"{_fmt(rs and rs['latency_us'] and rs['latency_us']['p99'])} | {_fmt(ratio, 2)}× | "
            f"{_fmt(rs and rs['server_latency_us'] and rs['server_latency_us']['p50'])} | "
            f"{_fmt(py and py.get('latency_us') and py['latency_us']['p50'])} / "
            f"{_fmt(py and py.get('latency_us') and py['latency_us']['p99'])} | "
            f"{'yes' if ratio is not None and ratio <= 1.2 else 'no'} | "
            f"{_fmt(stream['latency_us']['p50']) if stream else '—'} |")
    variants = sorted({r["label"] for r in results if r.get("label", "").startswith("rust:")
                       and r["label"] != "rust:default"})
    if variants:
        lines += ["", "Server variants, one session (p50 µs): " + "; ".join(
            f"`{v}` " + ", ".join(
                f"{d} {_fmt((_find(results, mode='stop_check', detector=d, sessions=1, label=v) or {}).get('latency_us', {}).get('p50'))}"
                for d in detectors) for v in variants)]
    # target 2: sessions at 10 Hz
    lines += ["", "### Concurrent sessions at 10 Hz (target: 64 sessions p99 ≤ 10 ms, no errors)", "",
              "| detector | sessions | p50 | p99 | p99.9 | steps/s | late steps | errors | server CPU % | "
              "server RSS peak MiB | met |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for d in detectors:
        for label in ("rust:default", *variants, "python-grpcio"):
            for n in (8, 64, 256):
                r = _find(results, mode="stop_check", detector=d, sessions=n, rate_hz=10.0, label=label)
                if not r or not r.get("latency_us"):
                    continue
                lat, srv = r["latency_us"], r.get("server") or {}
                met = "yes" if lat["p99"] <= 10_000 and r["errors"] == 0 else "no"
                lines.append(
                    f"| {d} ({label}) | {n} | {_fmt(lat['p50'])} | {_fmt(lat['p99'])} | "
                    f"{_fmt(lat['p999'])} | {_fmt(r['steps_per_s'])} | {r['late_steps']} | "
                    f"{r['errors']} | {_fmt(srv.get('cpu_percent'))} | "
                    f"{_fmt((srv.get('rss_kib_peak') or 0) / 1024, 1)} | {met if n == 64 else ''} |")
    # target 3: saturation
    lines += ["", "### Saturation throughput, sessions as fast as possible (target ≥ 3 × Python grpcio)",
              "", "| detector | sessions | Rust steps/s (p99 µs) | Python grpcio steps/s (p99 µs) | "
              "ratio | Rust CPU % | met |", "|---|---|---|---|---|---|---|"]
    for d in detectors:
        for n in args.saturation_sessions:
            rs = _find(results, mode="stop_check", detector=d, sessions=int(n), rate_hz=0.0,
                       label="rust:default")
            py = _find(results, mode="stop_check", detector=d, sessions=int(n), rate_hz=0.0,
                       label="python-grpcio")
            if not rs:
                continue
            ratio = rs["steps_per_s"] / py["steps_per_s"] if py and py.get("steps_per_s") else None
            lines.append(
                f"| {d} | {n} | {_fmt(rs['steps_per_s'])} ({_fmt(rs['latency_us'] and rs['latency_us']['p99'])}) | "
                f"{_fmt(py and py.get('steps_per_s'))} ({_fmt(py and py.get('latency_us') and py['latency_us']['p99'])}) | "
                f"{_fmt(ratio, 1)}× | {_fmt((rs.get('server') or {}).get('cpu_percent'))} | "
                f"{'yes' if ratio is not None and ratio >= 3 else 'no'} |")
    # target 4: batch scoring
    lines += ["", f"### Batch scoring, {args.test_episodes} test episodes (target: ScoreEpisodes ≥ 10 × "
              "per-prefix Python loop)", "",
              "| detector | Python per-prefix loop prefixes/s | Python forward per episode prefixes/s | "
              "Rust ScoreEpisodes prefixes/s | ratio vs loop | ratio vs Python forward | met |",
              "|---|---|---|---|---|---|---|"]
    for d in detectors:
        pl = _find(results, mode="prefix_loop", bundle=d)
        se = _find(results, mode="score_episodes", detector=d, label="rust:default")
        ratio = se["prefix_scores_per_s"] / pl["prefix_scores_per_s"] if se and pl else None
        ratio_f = se["prefix_scores_per_s"] / pl["forward_prefix_scores_per_s"] if se and pl else None
        lines.append(f"| {d} | {_fmt(pl and pl['prefix_scores_per_s'])} | "
                     f"{_fmt(pl and pl['forward_prefix_scores_per_s'])} | "
                     f"{_fmt(se and se['prefix_scores_per_s'])} | {_fmt(ratio, 1)}× | "
                     f"{_fmt(ratio_f, 2)}× | {'yes' if ratio is not None and ratio >= 10 else 'no'} |")
    # target 5: memory
    lines += ["", "### Resident memory per open session (target ≤ 64 KiB + buffered steps)", "",
              "| detector | sessions | steps buffered | RSS KiB / session | buffered KiB | beyond buffer | met |",
              "|---|---|---|---|---|---|---|"]
    for d in detectors:
        for r in results:
            if r.get("mode") == "memory" and r.get("detector") == d:
                met = "yes" if r["errors"] == 0 and r["rss_kib_per_session_beyond_buffer"] <= 64 else "no"
                lines.append(f"| {d} | {r['sessions']} | {r['steps_buffered']} | "
                             f"{_fmt(r['rss_kib_per_session'], 1)} | {_fmt(r['buffered_kib_per_session'], 1)} | "
                             f"{_fmt(r['rss_kib_per_session_beyond_buffer'], 1)} | {met} |")
    lines += ["", "Raw results: `bench/out/results/results.json` (one object per run).", "", END]
    block = "\n".join(lines)
    text = path.read_text() if path.exists() else f"# Benchmarks\n\n{BEGIN}\n{END}\n"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1]
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="policystop.serving_bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("inprocess")
    p.add_argument("bundle", type=Path)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-seconds", type=float, default=60)

    p = sub.add_parser("prefix-loop")
    p.add_argument("bundle", type=Path)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-seconds", type=float, default=20)

    p = sub.add_parser("grpcio-server")
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--listen", default="127.0.0.1:50061")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-workers", type=int, default=300,
                   help="one thread per open stream (grpcio's sync server)")

    p = sub.add_parser("report", help="rewrite BENCHMARKS.md from a results directory")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--benchmarks-md", default=str(REPO / "BENCHMARKS.md"))
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--test-episodes", type=int, default=200)
    p.add_argument("--saturation-sessions", type=int, nargs="+", default=[8])

    p = sub.add_parser("run-all")
    p.add_argument("--models", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--detectors", default="", help="comma list; default all bundles")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--server-bin", default=str(REPO / "target/release/policystop-server"))
    p.add_argument("--loadgen", default=str(REPO / "target/release/policystop-loadgen"))
    p.add_argument("--inprocess-episodes", type=int, default=10)
    p.add_argument("--single-episodes", type=int, default=10)
    p.add_argument("--test-episodes", type=int, default=200)
    p.add_argument("--prefix-loop-seconds", type=float, default=15)
    p.add_argument("--saturation-sessions", type=int, nargs="+", default=[8])
    p.add_argument("--saturation-seconds", type=float, default=15)
    p.add_argument("--max-seconds", type=float, default=60)
    p.add_argument("--variant", action="append",
                   help="NAME=FLAGS: also measure one session with these server flags")
    p.add_argument("--benchmarks-md", default=str(REPO / "BENCHMARKS.md"))

    args = parser.parse_args(argv)
    if args.command == "inprocess":
        print(json.dumps(inprocess(args.bundle, args.episodes, args.steps, args.threads,
                                   args.max_seconds)))
    elif args.command == "prefix-loop":
        print(json.dumps(prefix_loop(args.bundle, args.episodes, args.steps, args.threads,
                                     args.max_seconds)))
    elif args.command == "report":
        results = json.loads((args.out / "results.json").read_text())
        meta = json.loads((args.out / "machine.json").read_text())
        write_benchmarks_md(Path(args.benchmarks_md), results, meta, args)
    elif args.command == "grpcio-server":
        serve_grpcio(args.models, args.listen, args.threads, args.max_workers)
    else:
        Bench(args).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())

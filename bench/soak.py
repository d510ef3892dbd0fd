"""Soak test: many concurrent StopCheck sessions against a real server for a bounded time, with the
server's resident memory sampled from /proc and every error counted.

    python -m bench.soak --minutes 10                  # the documented run: 64 sessions, 10 Hz
    python -m bench.soak --minutes 2 --sessions 16     # shorter and smaller

Run from the repository root. It starts the server binary (`--server-bin`, `$POLICYSTOP_SERVER_BIN`
or the checkout's target/release/policystop-server) on a models directory: by default fresh fixture
bundles (`tests.fixtures.make_bundles`, horizon = `--steps`), or `--models-dir`. Each of
`--sessions` threads streams `--steps`-step episodes at `--hz`, back to back, each on a new session,
until the time is up. Every `--sample-s` seconds it prints the server's RSS (VmRSS), its peak
(VmHWM), its thread count, open sessions, steps so far, errors so far and the client-observed step
latency of the interval. At the end: the RSS growth from the end of the warm-up (the first full
episode) to the last sample, the growth over the second half of the run (a leak keeps growing,
caches level off), and a verdict: PASS when there were zero errors, the growth stayed within
`--max-growth-mib` (64) and the second half's within `--max-late-growth-mib` (16). Exit status 0 on
PASS, 1 otherwise.

An error is anything that is not an ordinary answer to a valid step: a fail-closed decision
(missed `--deadline-s`, broken stream), a rejected step (the soak sends only valid steps), a
refused open, a stream that does not end OK on close, or a server that does not exit cleanly.
Stops (threshold crossings) are counted apart: they are answers, not errors.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from policystop.serve import LocalServer, ServerStartError, find_server_binary


def proc_status(pid: int) -> dict[str, int]:
    """VmRSS, VmHWM (kB) and Threads of a process, from /proc/<pid>/status."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM", "Threads"):
            fields[key] = int(value.split()[0])
    return fields


@dataclasses.dataclass
class Counters:
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    steps: int = 0
    episodes: int = 0
    stops: int = 0
    errors: int = 0
    error_kinds: dict[str, int] = dataclasses.field(default_factory=dict)
    latencies: list[float] = dataclasses.field(default_factory=list)

    def error(self, kind: str) -> None:
        with self.lock:
            self.errors += 1
            self.error_kinds[kind] = self.error_kinds.get(kind, 0) + 1

    def take_latencies(self) -> list[float]:
        with self.lock:
            taken, self.latencies = self.latencies, []
        return taken


def open_sessions(server: LocalServer) -> int | None:
    """The server's open-session gauge, or None when the metrics endpoint does not answer."""
    try:
        text = server.metrics(timeout_s=2)
    except OSError:
        return None
    match = re.search(r"^policystop_sessions_open\s+(\S+)$", text, re.M)
    return int(float(match.group(1))) if match else 0


def planned(obs: np.ndarray, act: np.ndarray, plan_steps: int) -> np.ndarray | None:
    """Every step's plan [T, plan_steps, act_dim] for a detector that reads one (it refuses a step
    without it), else None: the episode's next actions, as a demonstration's plan."""
    if not plan_steps:
        return None
    from policystop.detectors.common import Trajectory, planned_chunks  # imports torch

    return planned_chunks(Trajectory(obs, act), plan_steps)


def session_worker(worker: int, target: str, detectors: list[str], episodes: list, hz: float,
                   deadline_s: float, end: float, counters: Counters) -> None:
    import grpc

    from policystop.client import SessionOpenError, StopCheckClient

    period = 1.0 / hz
    with StopCheckClient(target, step_deadline_s=deadline_s) as client:
        n = 0
        while time.monotonic() < end:
            detector = detectors[(worker + n) % len(detectors)]
            obs, act = episodes[(worker * 7 + n) % len(episodes)]
            try:
                session = client.open_session(detector, f"soak-{worker}-{n}")
            except SessionOpenError as error:
                counters.error(f"open {error.code.name}")
                time.sleep(period)
                n += 1
                continue
            plan = planned(obs, act, session.detector.plan_steps)
            tick = time.monotonic()
            for t in range(len(obs)):
                if time.monotonic() >= end:
                    break
                decision = session.step(obs[t], act[t],
                                        planned_actions=None if plan is None else plan[t])
                with counters.lock:
                    counters.steps += 1
                    counters.latencies.append(decision.client_latency_s)
                    if decision.stop and not decision.fail_closed and decision.accepted \
                            and decision.stop_index == t:
                        counters.stops += 1
                if decision.fail_closed:
                    counters.error(f"fail-closed {decision.fail_closed_cause}")
                elif not decision.accepted:
                    counters.error(f"rejected {decision.reason}")
                tick += period
                time.sleep(max(0.0, tick - time.monotonic()))
            status = session.close()
            if status != grpc.StatusCode.OK:
                counters.error(f"close {status}")
            with counters.lock:
                counters.episodes += 1
            n += 1


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run(args: argparse.Namespace) -> int:
    try:
        binary = find_server_binary(args.server_bin)
    except ServerStartError as error:
        raise SystemExit(str(error)) from None
    work = Path(tempfile.mkdtemp(prefix="policystop-soak-"))
    rng = np.random.default_rng(args.seed)
    if args.models_dir:
        models_dir = Path(args.models_dir)
        stats = None
    else:
        from tests.fixtures import make_bundles as mb  # imports torch: only when it is needed

        models_dir = work / "models"
        fixture = mb.make_fixture_bundles(models_dir, max_horizon=args.steps)
        stats = fixture.statistics

    server = LocalServer(models_dir, work / "server.log", binary=binary, metrics=True,
                         extra_args=("--max-sessions", str(max(args.sessions * 2, 16)),
                                     "--inference-workers", str(args.workers)))
    counters = Counters()
    samples: list[dict] = []
    try:
        try:
            server.start()
        except ServerStartError as error:
            raise SystemExit(str(error)) from None
        from policystop.client import StopCheckClient

        with StopCheckClient(server.target) as probe:
            infos = [d for d in probe.list_detectors() if d.calibration is not None]
        if args.detector:
            infos = [d for d in infos if d.name in args.detector.split(",")]
        if not infos:
            raise SystemExit("no calibrated detector to stream to")
        if stats is not None:
            episodes = [mb.normal_episode(stats, seed=args.seed + i, length=args.steps)
                        for i in range(16)]
        else:
            d = infos[0]
            if any((i.obs_dim, i.act_dim) != (d.obs_dim, d.act_dim) for i in infos):
                infos = [i for i in infos if (i.obs_dim, i.act_dim) == (d.obs_dim, d.act_dim)]
            steps = min(args.steps, min(i.max_horizon for i in infos))
            episodes = [(0.1 * rng.standard_normal((steps, d.obs_dim), dtype=np.float32),
                         0.1 * rng.standard_normal((steps, d.act_dim), dtype=np.float32))
                        for _ in range(16)]
        detectors = [i.name for i in infos]
        started = time.monotonic()
        end = started + args.minutes * 60.0
        print(f"soak: {args.sessions} sessions x {len(episodes[0][0])}-step episodes at "
              f"{args.hz:g} Hz on {', '.join(detectors)} for {args.minutes:g} min; server pid "
              f"{server.process.pid}, log {server.log_path}", flush=True)
        threads = [threading.Thread(target=session_worker, daemon=True, name=f"soak-{i}",
                                    args=(i, server.target, detectors, episodes, args.hz,
                                          args.deadline_s, end, counters))
                   for i in range(args.sessions)]
        for thread in threads:
            thread.start()
        header = (f"{'t_s':>6} {'rss_mib':>8} {'hwm_mib':>8} {'threads':>7} {'open':>5} "
                  f"{'steps':>8} {'errors':>6} {'p50_ms':>7} {'p99_ms':>7}")
        print(header, flush=True)
        next_sample = started
        while True:
            now = time.monotonic()
            alive = any(t.is_alive() for t in threads)
            if now >= next_sample or not alive:
                status = proc_status(server.process.pid)
                lat = counters.take_latencies()
                sample = {"t_s": round(now - started, 1), "rss_mib": status["VmRSS"] / 1024,
                          "hwm_mib": status["VmHWM"] / 1024, "threads": status["Threads"],
                          "open_sessions": open_sessions(server), "steps": counters.steps,
                          "errors": counters.errors, "p50_ms": percentile(lat, 50) * 1e3,
                          "p99_ms": percentile(lat, 99) * 1e3}
                samples.append(sample)
                print(f"{sample['t_s']:>6.0f} {sample['rss_mib']:>8.1f} {sample['hwm_mib']:>8.1f}"
                      f" {sample['threads']:>7} {sample['open_sessions']!s:>5}"
                      f" {sample['steps']:>8} {sample['errors']:>6} {sample['p50_ms']:>7.2f}"
                      f" {sample['p99_ms']:>7.2f}", flush=True)
                next_sample += args.sample_s
            if not alive:
                break
            time.sleep(min(0.5, max(0.0, next_sample - time.monotonic())))
        for thread in threads:
            thread.join(30)
    finally:
        exit_code = server.stop(30)
    if exit_code != 0:
        counters.error(f"server exit {exit_code}")

    warmup_s = len(episodes[0][0]) / args.hz
    baseline = next((s for s in samples if s["t_s"] >= warmup_s), samples[-1] if samples else None)
    last = samples[-1] if samples else None
    growth = (last["rss_mib"] - baseline["rss_mib"]) if baseline and last else float("nan")
    peak = max((s["rss_mib"] for s in samples), default=float("nan"))
    # A leak grows steadily; caches fill and stop. The second half of the run must be flat.
    half = next((s for s in samples if s["t_s"] >= (last["t_s"] if last else 0) / 2), None)
    late_growth = (last["rss_mib"] - half["rss_mib"]) if half and last else float("nan")
    passed = (counters.errors == 0 and growth <= args.max_growth_mib
              and late_growth <= args.max_late_growth_mib)
    summary = {"sessions": args.sessions, "minutes": args.minutes, "hz": args.hz,
               "steps": counters.steps, "episodes": counters.episodes, "stops": counters.stops,
               "errors": counters.errors, "error_kinds": counters.error_kinds,
               "rss_baseline_mib": baseline and baseline["rss_mib"],
               "rss_baseline_t_s": baseline and baseline["t_s"],
               "rss_last_mib": last and last["rss_mib"], "rss_peak_mib": peak,
               "rss_growth_mib": growth, "max_growth_mib": args.max_growth_mib,
               "rss_late_growth_mib": late_growth,
               "max_late_growth_mib": args.max_late_growth_mib,
               "server_exit": exit_code, "verdict": "PASS" if passed else "FAIL"}
    print(f"steps {counters.steps}, episodes {counters.episodes}, stops {counters.stops}, "
          f"errors {counters.errors} {counters.error_kinds or ''}")
    print(f"RSS after warm-up (t={summary['rss_baseline_t_s']} s) "
          f"{summary['rss_baseline_mib']:.1f} MiB, last {summary['rss_last_mib']:.1f} MiB, "
          f"peak {peak:.1f} MiB, growth {growth:+.1f} MiB (bound {args.max_growth_mib:g} MiB), "
          f"in the second half {late_growth:+.1f} MiB (bound {args.max_late_growth_mib:g} MiB); "
          f"server exit {exit_code}: {summary['verdict']}")
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": summary, "samples": samples}, indent=2))
    return 0 if passed else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bench.soak", description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="duration (default 10)")
    parser.add_argument("--sessions", type=int, default=64, help="concurrent sessions")
    parser.add_argument("--steps", type=int, default=200, help="steps per episode")
    parser.add_argument("--hz", type=float, default=10.0, help="steps per second per session")
    parser.add_argument("--deadline-s", type=float, default=0.5,
                        help="client step deadline; a miss counts as an error")
    parser.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period")
    parser.add_argument("--max-growth-mib", type=float, default=64.0,
                        help="allowed RSS growth after warm-up for PASS")
    parser.add_argument("--max-late-growth-mib", type=float, default=16.0,
                        help="allowed RSS growth over the second half of the run for PASS")
    parser.add_argument("--models-dir", help="serve these bundles instead of fresh fixtures")
    parser.add_argument("--detector", help="comma list of detectors to use (default: all "
                        "calibrated ones)")
    parser.add_argument("--server-bin", help="the policystop-server binary")
    parser.add_argument("--workers", type=int, default=2, help="server inference workers")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="write the samples and the summary as JSON here")
    return parser


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

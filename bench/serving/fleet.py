"""Fleet capacity: what the balancer's hop costs, and how many robots one core serves per kind.

    python -m bench.serving.fleet --models bench/out/models --out bench/out/fleet

Run from the repository root after bench/make_bench_bundles.sh; needs Debian's `haproxy` on this
machine (`apt-get install haproxy`) and the release build of policystop-server and
policystop-loadgen. The balancer is HAProxy with the fleet's own configuration,
deploy/balancer/haproxy.cfg, its addresses set through the environment as the image sets them.

- **Hop**: one server (core 1) and HAProxy (core 0, beside the load generator) in front of it;
  the same StopCheck load (`--hop-sessions` sessions at 10 Hz, `--steps` steps) straight to the
  server and through HAProxy, alternated `--repeats` times in one run. The backend is this one
  server, so only the hop differs.
- **Capacity**: for each bundle, a server pinned to one core (taskset, one inference worker, one
  intra-op thread) under 10 Hz sessions from a load generator on the other core; the session count
  doubles from 4 while p99 <= 10 ms with no error, then the midpoint between the last pass and
  the first miss is tried once. The largest passing count is the kind's sessions per core.

Writes `fleet.json` to `--out` and prints a Markdown summary for BENCHMARKS.md. On a 2-core machine
the load generator and HAProxy share core 0: a replica's core is its own, the client's is not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import tempfile
import time
from pathlib import Path

from policystop.serve import LocalServer, free_port

REPO = Path(__file__).resolve().parents[2]
P99_BUDGET_US = 10_000


class Fleet:
    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.results: dict = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                          "haproxy": haproxy_version(args.haproxy)},
                              "hop": [], "capacity": {}}

    def save(self) -> None:
        (self.out / "fleet.json").write_text(json.dumps(self.results, indent=1))

    def server(self, core: str, *extra: str) -> LocalServer:
        port = free_port()
        server = LocalServer(self.args.models, self.out / f"server-{port}.log",
                             binary=self.args.server_bin, port=port,
                             extra_args=("--max-sessions", "4096", *extra))
        server.args = ["taskset", "-c", core, *server.args]
        return server.start()

    def loadgen(self, target: str, pid: int, detector: str, sessions: int) -> dict:
        command = ["taskset", "-c", "0", str(self.args.loadgen), "--target", f"http://{target}",
                   "--server-pid", str(pid), "stop-check", "--detector", detector,
                   "--sessions", str(sessions), "--steps", str(self.args.steps),
                   "--rate-hz", "10", "--max-seconds", "120"]
        out = subprocess.run(command, capture_output=True, text=True, timeout=300)
        if out.returncode != 0:
            return {"failed": out.stderr[-2000:], "sessions": sessions}
        return json.loads(out.stdout.strip().splitlines()[-1])

    def hop(self, detector: str) -> None:
        server = self.server("1")
        port = free_port()
        config = REPO / "deploy/balancer/haproxy.cfg"
        env = {**os.environ, "POLICYSTOP_BALANCER_LISTEN": f"127.0.0.1:{port}",
               "POLICYSTOP_REPLICAS": server.target, "POLICYSTOP_DNS": "127.0.0.1:53"}
        with tempfile.TemporaryDirectory() as tmp:
            # The image keeps the check and the probe in /opt/policystop/bin; here, the checkout's.
            check = REPO / "deploy/balancer/grpc-health-check"
            probe_dir = Path(self.args.probe).parent
            # and one replica at a fixed address instead of the DNS-filled slots.
            text = (config.read_text()
                    .replace("/opt/policystop/bin/grpc-health-check", str(check))
                    .replace(":/opt/policystop/bin", f":{probe_dir}"))
            text = re.sub(r"server-template .*", f"server replica1 {server.target}", text)
            cfg = Path(tmp) / "haproxy.cfg"
            cfg.write_text(text)
            balancer = subprocess.Popen(["taskset", "-c", "0", self.args.haproxy, "-db", "-f", str(cfg)],
                                        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
            try:
                wait_serving(f"127.0.0.1:{port}")
                for repeat in range(self.args.repeats):
                    for route, target in (("direct", server.target), ("balanced", f"127.0.0.1:{port}")):
                        result = self.loadgen(target, server.process.pid, detector, self.args.hop_sessions)
                        result.update(route=route, repeat=repeat)
                        self.results["hop"].append(result)
                        self.save()
                        print(f"hop {route} #{repeat}: {summary(result)}", flush=True)
            finally:
                balancer.terminate()
                balancer.wait(10)
                server.stop()

    def capacity(self, detector: str) -> None:
        runs = []
        server = self.server("1", "--inference-workers", "1", "--intra-op-threads", "1")
        try:
            def trial(n: int) -> bool:
                result = self.loadgen(server.target, server.process.pid, detector, n)
                runs.append(result)
                print(f"capacity {detector} {n}: {summary(result)}", flush=True)
                return passes(result)

            n, best, worst = 4, 0, None
            while n <= self.args.max_sessions:
                if not trial(n):
                    worst = n
                    break
                best, n = n, n * 2
            if worst is not None and best and worst - best > 8:
                middle = (best + worst) // 2
                if trial(middle):
                    best = middle
        finally:
            server.stop()
        kind = json.loads((Path(self.args.models) / detector / "manifest.json").read_text())["kind"]
        self.results["capacity"][detector] = {"kind": kind, "sessions_per_core": best,
                                              "first_miss": worst, "runs": runs}
        self.save()


def passes(result: dict) -> bool:
    return ("failed" not in result and result["errors"] == 0
            and result["latency_us"]["p99"] <= P99_BUDGET_US and not result["truncated_by_time"])


def summary(result: dict) -> str:
    if "failed" in result:
        return "FAILED " + result["failed"][-200:]
    lat = result["latency_us"]
    return (f"{result['sessions']} sessions p50 {lat['p50']} us p99 {lat['p99']} us, "
            f"{result['errors']} errors, {result['steps_per_s']:.0f} steps/s")


def haproxy_version(binary: str) -> str:
    try:
        return subprocess.run([binary, "-v"], capture_output=True, text=True).stdout.split("\n")[0]
    except OSError:
        return "not found"


def wait_serving(target: str, timeout_s: float = 30.0) -> None:
    from policystop.serve import SERVING, health_status

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if health_status(target, "", timeout_s=1.0) == SERVING:
                return
        except Exception:  # noqa: BLE001 -- not up yet
            pass
        time.sleep(0.2)
    raise TimeoutError(f"the balancer on {target} is not SERVING after {timeout_s} s")


def markdown(results: dict) -> str:
    lines = []
    hop = results["hop"]
    if hop:
        lines += ["| route | p50 µs (median of runs) | p99 µs (median of runs) | errors |",
                  "|---|---:|---:|---:|"]
        medians = {}
        for route in ("direct", "balanced"):
            runs = [r for r in hop if r.get("route") == route and "failed" not in r]
            p50 = sorted(r["latency_us"]["p50"] for r in runs)
            p99 = sorted(r["latency_us"]["p99"] for r in runs)
            if not runs:
                continue
            medians[route] = (p50[len(p50) // 2], p99[len(p99) // 2])
            lines.append(f"| {route} | {medians[route][0]} | {medians[route][1]} | "
                         f"{sum(r['errors'] for r in runs)} |")
        if len(medians) == 2:
            lines.append(f"| **added by the hop** | **{medians['balanced'][0] - medians['direct'][0]}** | "
                         f"**{medians['balanced'][1] - medians['direct'][1]}** | |")
        lines.append("")
    if results["capacity"]:
        lines += ["| detector | kind | sessions at 10 Hz per core (p99 ≤ 10 ms) | first miss | p99 µs at the capacity |",
                  "|---|---|---:|---:|---:|"]
        for name, c in results["capacity"].items():
            at = [r for r in c["runs"] if r.get("sessions") == c["sessions_per_core"] and "failed" not in r]
            p99 = at[0]["latency_us"]["p99"] if at else "–"
            lines.append(f"| {name} | {c['kind']} | {c['sessions_per_core']} | {c['first_miss'] or '–'} | {p99} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", default="bench/out/models")
    parser.add_argument("--out", default="bench/out/fleet")
    parser.add_argument("--detectors", help="comma-separated bundle names (default: all)")
    parser.add_argument("--hop-detector", help="bundle for the hop runs (default: the mlp_ensemble one)")
    parser.add_argument("--hop-sessions", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--max-sessions", type=int, default=1024)
    parser.add_argument("--skip-hop", action="store_true")
    parser.add_argument("--skip-capacity", action="store_true")
    parser.add_argument("--haproxy", default="haproxy")
    parser.add_argument("--server-bin", default=str(REPO / "target/release/policystop-server"))
    parser.add_argument("--loadgen", default=str(REPO / "target/release/policystop-loadgen"))
    parser.add_argument("--probe", default=str(REPO / "target/health-probe/release/policystop-health-probe"))
    args = parser.parse_args()
    models = Path(args.models)
    detectors = sorted(p.name for p in models.iterdir() if (p / "manifest.json").exists())
    if args.detectors:
        detectors = [d for d in detectors if d in args.detectors.split(",")]
    fleet = Fleet(args)
    if not args.skip_hop:
        hop = args.hop_detector or next(d for d in detectors if "mlp" in d)
        fleet.hop(hop)
    if not args.skip_capacity:
        for detector in detectors:
            fleet.capacity(detector)
    print(markdown(fleet.results))


if __name__ == "__main__":
    main()

"""The results section of BENCHMARKS.md, written from a results directory (results.json, one
object per run, and machine.json) between its `results:begin` and `results:end` markers; the rest
of the file is kept. `run_all` calls it at the end of a run; on its own it redoes only that step:

    python -m bench.serving.report --out bench/out/results
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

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
    planning = sorted({f"{r['bundle']} ({r['plan_steps']})" for r in results
                       if r.get("mode") == "inprocess" and r.get("plan_steps")})
    if planning:  # their steps carry more than the others', so the reader should know which
        lines += [f"Detectors that read the policy's plan (plan steps): {', '.join(planning)}; "
                  "each step carries a plan of that many actions (in process the next "
                  "actions, from the load generator zeros), as the module reads it.", ""]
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
    lines += ["", f"Raw results: `{Path(args.out) / 'results.json'}` (one object per run).", "", END]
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
    parser = argparse.ArgumentParser(prog="bench.serving.report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--benchmarks-md", default=str(REPO / "BENCHMARKS.md"))
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--test-episodes", type=int, default=200)
    parser.add_argument("--saturation-sessions", type=int, nargs="+", default=[8])
    args = parser.parse_args(argv)
    results = json.loads((args.out / "results.json").read_text())
    meta = json.loads((args.out / "machine.json").read_text())
    write_benchmarks_md(Path(args.benchmarks_md), results, meta, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

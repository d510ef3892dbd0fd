"""Interim `evaluate` stand-in for the compose check until `policystop benchmark` lands.

    python fixture_evaluate.py --server HOST:PORT --models /work/runs/models --report DIR

Against a running server serving the fixture bundles of tests/fixtures/make_bundles.py (the
folder must be on PYTHONPATH): ScoreEpisodes on normal and planted episodes, then one guarded
StopCheck episode of each kind; the planted one must stop at its planted step, the normal one
must finish. Writes DIR/summary.json and DIR/summary.md; exits 1 if an expectation fails.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path

import numpy as np

import make_bundles as mb
from policystop.client import StopCheckClient


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--server", required=True)
    parser.add_argument("--report", required=True, type=Path)
    parser.add_argument("--detector", default=mb.RUNMAX)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    stats = mb.fixture_statistics(6, 2, 7)  # what make_fixture_bundles() uses by default
    client = StopCheckClient(args.server, step_deadline_s=5.0)
    detectors = [d.name for d in client.list_detectors()]
    normal = mb.normal_episode(stats, seed=100 + args.seed, length=50)
    planted = mb.planted_episode(stats, seed=200 + args.seed, length=50, at=17)
    scored = client.score_episodes(args.detector, [normal, planted])

    guarded = {}
    for name, (obs, act) in {"normal": normal, "planted": planted}.items():
        started = time.monotonic()
        with client.open_session(args.detector, episode_id=f"{socket.gethostname()}-{name}") as session:
            stop_step = None
            for t in range(len(obs)):
                decision = session.step(obs[t], act[t])
                if decision.stop:
                    stop_step = t
                    break
        guarded[name] = {"stop_step": stop_step, "steps": (stop_step + 1) if stop_step is not None else len(obs),
                         "seconds": round(time.monotonic() - started, 3)}

    summary = {
        "server": args.server, "client": socket.gethostname(), "detectors": detectors,
        "score_episodes": {"normal_stop_index": scored[0].stop_index,
                           "planted_stop_index": scored[1].stop_index,
                           "normal_max_score": float(np.max(scored[0].scores))},
        "guarded": guarded,
    }
    checks = {
        "normal episode is not stopped (ScoreEpisodes)": scored[0].stop_index is None,
        "planted episode stops at step 17 (ScoreEpisodes)": scored[1].stop_index == 17,
        "guarded normal episode finishes": guarded["normal"]["stop_step"] is None,
        "guarded planted episode stops at step 17": guarded["planted"]["stop_step"] == 17,
    }
    summary["checks"] = checks
    args.report.mkdir(parents=True, exist_ok=True)
    (args.report / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = ["# Compose check (fixture bundles)", "", f"server `{args.server}`, client `{summary['client']}`,"
             f" detectors: {', '.join(detectors)}", "", "| check | result |", "|---|---|"]
    lines += [f"| {name} | {'ok' if ok else 'FAILED'} |" for name, ok in checks.items()]
    (args.report / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())

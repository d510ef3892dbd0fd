"""The `evaluate` subcommand: the paper's tables through a server's ScoreEpisodes."""

from __future__ import annotations

import argparse
from pathlib import Path

from policystop.client import StopCheckClient
from policystop.evaluate import evaluate, markdown
from policystop.paper_reference import PAPER_TABLES, comparison_markdown, write_comparison


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("evaluate", help="the paper's tables through the server's ScoreEpisodes")
    p.add_argument("--bundles", required=True, type=Path,
                   help="models directory: its bundles are the detectors to evaluate")
    p.add_argument("--test", required=True, type=Path, help="labelled test rollouts (zarr)")
    p.add_argument("--out", default=Path("report"), type=Path)
    p.add_argument("--server", help="HOST:PORT of a server serving --bundles (default: start one)")
    p.add_argument("--server-bin", help="policystop-server binary (default: the repository build)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--paper-task", choices=sorted(PAPER_TABLES),
                   help="also write paper_comparison.{md,json}: ours beside the paper's table for this task")
    p.set_defaults(func=evaluate_command)


def evaluate_command(args: argparse.Namespace) -> int:
    from policystop.serve import LocalServer

    names = sorted(p.parent.name for p in args.bundles.glob("*/manifest.json"))
    if not names:
        raise SystemExit(f"no bundles under {args.bundles}")

    def run(target: str) -> None:
        with StopCheckClient(target) as client:
            evaluation = evaluate(client, names, args.test, args.out, plots=not args.no_plots)
        print(markdown(evaluation))
        if args.paper_task:
            print(comparison_markdown(evaluation, write_comparison(evaluation, args.paper_task, args.out)))

    if args.server:
        run(args.server)
    else:
        with LocalServer(args.bundles, args.out / "server.log", binary=args.server_bin) as server:
            run(server.target)
    return 0

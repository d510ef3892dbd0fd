"""The `benchmark` subcommand: the whole pipeline (`policystop.benchmark`) for one or all tasks."""

from __future__ import annotations

import argparse
from pathlib import Path

from policystop.benchmark.presets import (OVERRIDABLE_COUNTS, PRESETS, STAGE_GROUPS,
                                         BenchmarkConfig)
from policystop.commands import add_assistive_gym_options
from policystop.envs.registry import TASKS, known_tasks


def register(subparsers: argparse._SubParsersAction) -> None:
    defaults = BenchmarkConfig()
    p = subparsers.add_parser("benchmark", help="the whole chain: demos to guarded rollouts and report")
    p.add_argument("--preset", choices=sorted(PRESETS), default=defaults.preset_name)
    p.add_argument("--tasks", default=",".join(defaults.tasks),
                   help=f"'all' (our four) or a comma list of {','.join(known_tasks())}")
    p.add_argument("--workdir", default=defaults.workdir, type=Path)
    p.add_argument("--report", default=defaults.report, type=Path)
    p.add_argument("--stages", choices=STAGE_GROUPS, default=defaults.stages)
    p.add_argument("--server", help="HOST:PORT of a running server (default: start one)")
    p.add_argument("--server-bin", help="policystop-server binary (default: the repository build)")
    p.add_argument("--token-file", help="bearer token for a server that requires one")
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--workers", type=int, default=defaults.workers)
    p.add_argument("--guard-episodes", type=int, metavar="N",
                   help="guarded rollouts per detector on the first N test seeds (default: the "
                        "preset's: 200 per detector at paper size)")
    p.add_argument("--calibration-episodes", type=int, metavar="N",
                   help="policy rollouts that calibrate the thresholds, seeds 200000... (default: "
                        "the preset's: 200; only where the preset calibrates on rollouts)")
    p.add_argument("--dynamics-episodes", type=int, metavar="N",
                   help="unlabelled policy rollouts for the kinds that learn the dynamics, seeds "
                        "300000... (default: the preset's: 200)")
    p.add_argument("--alpha", type=float, metavar="A",
                   help="the false-stop rate every bundle is calibrated to (default: the "
                        "preset's: 0.1 embedded, 0.05 at paper size)")
    p.add_argument("--demonstrations", default=defaults.demonstrations, metavar="SOURCE",
                   help="where the demonstrations come from: scripted (default; collected), "
                        "ppo:<model dir> (a train-expert model; collected), teleop:<zarr> or the "
                        "path of a store or replay buffer (copied in)")
    add_assistive_gym_options(p)
    p.set_defaults(func=benchmark_command)


def benchmark_command(args: argparse.Namespace) -> int:
    from policystop.benchmark.pipeline import run

    tasks = list(TASKS) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",")]
    unknown = set(tasks) - set(known_tasks())
    if unknown:
        raise SystemExit(f"unknown tasks {sorted(unknown)}; known: {', '.join(known_tasks())}")
    for count in OVERRIDABLE_COUNTS:
        if getattr(args, count) is not None and getattr(args, count) < 1:
            raise SystemExit(f"--{count.replace('_', '-')} must be at least 1, got "
                             f"{getattr(args, count)}")
    if args.alpha is not None and not 0.0 < args.alpha < 1.0:
        raise SystemExit(f"--alpha must be in (0, 1), got {args.alpha}")
    calibrates_on_rollouts = PRESETS[args.preset].calibration_source == "rollouts"
    if args.calibration_episodes is not None and not calibrates_on_rollouts:
        raise SystemExit(f"--calibration-episodes: the {args.preset} preset calibrates on "
                         "held-out demonstrations, not on policy rollouts")
    token = Path(args.token_file).read_text().strip() if args.token_file else None
    from policystop.benchmark.sources import DemonstrationSpecError, parse_demonstrations

    try:
        parse_demonstrations(args.demonstrations)
    except DemonstrationSpecError as error:
        raise SystemExit(str(error)) from None
    return run(BenchmarkConfig(
        preset_name=args.preset, **{count: getattr(args, count) for count in OVERRIDABLE_COUNTS},
        tasks=tuple(tasks), workdir=args.workdir, report=args.report, stages=args.stages,
        alpha=args.alpha, seed=args.seed, server=args.server, server_bin=args.server_bin,
        workers=args.workers, token=token, demonstrations=args.demonstrations))

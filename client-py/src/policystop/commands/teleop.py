"""The teleoperation subcommand: `teleop` (policystop.experts.teleop; docs/teleop.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from policystop.envs.registry import TASKS
from policystop.horizon import MAX_EPISODE_STEPS


def register(subparsers: argparse._SubParsersAction) -> None:
    teleop = subparsers.add_parser(
        "teleop", help="drive a task's tool from the keyboard in a pybullet window and record "
                       "the episodes you keep (zarr)")
    teleop.add_argument("--task", required=True, choices=sorted(TASKS))
    teleop.add_argument("--out", required=True, type=Path,
                        help="the store (zarr); an existing teleoperation store is appended to")
    teleop.add_argument("--seed-start", type=int, default=0,
                        help="the first episode's seed (an existing store resumes after its "
                             "last seed)")
    teleop.add_argument("--episodes", type=int, default=None,
                        help="stop after this many kept episodes (default: until Esc)")
    teleop.add_argument("--max-steps", type=int, default=MAX_EPISODE_STEPS,
                        help="the episode's step limit")
    teleop.add_argument("--speed", type=float, default=None,
                        help="m/s of the tool while a motion key is held (default 0.1)")
    teleop.set_defaults(func=teleop_command)


def teleop_command(args: argparse.Namespace) -> int:
    from policystop.experts.teleop import DEFAULT_SPEED, Teleoperation

    session = Teleoperation(args.task, args.out, seed_start=args.seed_start,
                            episodes=args.episodes, max_steps=args.max_steps,
                            speed=args.speed if args.speed is not None else DEFAULT_SPEED,
                            log=lambda line: print(line, flush=True))
    report = session.run()
    print(f"{report.task}: kept {report.kept}, discarded {report.discarded} this session; "
          f"{report.stored} episodes in {report.out}; next seed {report.next_seed}", flush=True)
    return 0

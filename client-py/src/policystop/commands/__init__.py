"""The `policystop` subcommands, one module per group, wired together by `policystop.cli`.

Each module's `register(subparsers)` adds its subcommands; each subcommand sets `func(args)`,
which translates the parsed arguments into library calls, prints, and returns the exit status.
Only this package parses arguments.

    sim         collect, render-episode, sim-benchmark
    lerobot     import-lerobot, export-lerobot
    policy      train-policy, rollout, policy-benchmark
    detectors   train-detectors, calibrate
    evaluate    evaluate
    benchmark   benchmark

Commands that build envs take `add_assistive_gym_options`, applied by `policystop.cli`.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_assistive_gym_options(parser: argparse.ArgumentParser) -> None:
    """The options of every command that builds envs, for the tasks assistive:<task>."""
    group = parser.add_argument_group(
        "the AssistiveGym fork (tasks assistive:feeding, ...; docs/assistive-gym.md)")
    group.add_argument("--assistive-gym", metavar="PATH",
                       help="a checkout of the fork (default: $POLICYSTOP_ASSISTIVE_GYM, else an "
                            "installed assistive_gym)")
    group.add_argument("--assistive-gym-compat", action="store_true",
                       help="run the fork on PyPI pybullet: emulate its patched bullet3 and stand "
                            "in for its unused imports (also $POLICYSTOP_ASSISTIVE_GYM_COMPAT=1)")


def apply_assistive_gym_options(args: argparse.Namespace) -> None:
    """Hand the options to every env the command builds, in this process and in its workers
    (which inherit the environment)."""
    from policystop.envs.assistive_compat import COMPAT_ENV, FORK_PATH_ENV

    if getattr(args, "assistive_gym", None):
        os.environ[FORK_PATH_ENV] = str(Path(args.assistive_gym).expanduser().resolve())
    if getattr(args, "assistive_gym_compat", False):
        os.environ[COMPAT_ENV] = "1"

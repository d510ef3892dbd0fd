"""The `policystop` command line: one entry point over every stage of the pipeline."""

from __future__ import annotations

import argparse
import sys

from policystop.commands import (apply_assistive_gym_options, benchmark, detectors, evaluate,
                                 expert, lerobot, policy, sim, teleop)

# Each group registers its own subcommands, in this order in --help; each subcommand sets `func`.
GROUPS = (sim, expert, teleop, lerobot, policy, detectors, evaluate, benchmark)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="policystop", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in GROUPS:
        group.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    apply_assistive_gym_options(args)
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())

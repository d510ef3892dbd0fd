"""The `policystop` command line: one entry point over every stage of the pipeline."""

from __future__ import annotations

import argparse
import sys

from policystop import benchmark, evaluate, soak
from policystop.detectors import commands as detector_commands
from policystop.envs import commands as sim_commands
from policystop.policy import commands as policy_commands

# Each stage registers its own subcommands; each subcommand sets `func`.
STAGES = (sim_commands, policy_commands, detector_commands, evaluate, benchmark, soak)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="policystop", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for stage in STAGES:
        stage.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())

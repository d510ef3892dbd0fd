"""LeRobot datasets in and out: `import-lerobot`, `export-lerobot`.

    policystop import-lerobot --dataset lerobot/feeding --out demos.zarr --task feeding \
        --state-keys observation.state,observation.gripper --action-keys action
    policystop export-lerobot --store demos.zarr --out lerobot/feeding
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from policystop.data import StoreError
from policystop.data.lerobot import LeRobotMapping, export_lerobot, import_lerobot


def _keys(text: str) -> tuple[str, ...]:
    keys = tuple(key.strip() for key in text.split(","))
    if not all(keys):
        raise argparse.ArgumentTypeError(f"{text!r}: a comma list of feature names")
    return keys


def register(subparsers: argparse._SubParsersAction) -> None:
    defaults = LeRobotMapping()
    into = subparsers.add_parser(
        "import-lerobot", help="read a local LeRobot v2.x dataset folder into a new zarr store "
                               "(successful demonstrations, seed = episode_index)")
    into.add_argument("--dataset", required=True, type=Path,
                      help="the dataset folder (meta/, data/)")
    into.add_argument("--out", required=True, type=Path, help="the new store (.zarr)")
    into.add_argument("--task",
                      help="our task name for the store's `task` attribute (e.g. feeding)")
    into.add_argument("--state-keys", type=_keys, default=defaults.state_keys,
                      help="features concatenated, in order, into the state "
                           f"(default {','.join(defaults.state_keys)})")
    into.add_argument("--action-keys", type=_keys, default=defaults.action_keys,
                      help="features concatenated, in order, into the action "
                           f"(default {','.join(defaults.action_keys)})")
    into.set_defaults(func=import_lerobot_command)

    out = subparsers.add_parser(
        "export-lerobot", help="write a zarr store (demonstrations or rollouts) as a LeRobot v2.1 "
                               "dataset folder")
    out.add_argument("--store", required=True, type=Path)
    out.add_argument("--out", required=True, type=Path, help="the new dataset folder")
    out.add_argument("--task", help="the task written to tasks.jsonl (default: the store's `task`)")
    out.set_defaults(func=export_lerobot_command)


def import_lerobot_command(args: argparse.Namespace) -> int:
    mapping = LeRobotMapping(state_keys=args.state_keys, action_keys=args.action_keys)
    try:
        store = import_lerobot(args.dataset, args.out, mapping, task=args.task)
    except StoreError as error:
        print(f"import-lerobot: {error}", file=sys.stderr)
        return 1
    print(f"{args.dataset}: {len(store)} episodes, {store.n_steps} steps into {args.out} "
          f"(state {store.attrs['obs_dim']}, action {store.attrs['act_dim']})")
    return 0


def export_lerobot_command(args: argparse.Namespace) -> int:
    try:
        info = export_lerobot(args.store, args.out, task=args.task)
    except StoreError as error:
        print(f"export-lerobot: {error}", file=sys.stderr)
        return 1
    print(f"{args.store}: {info['total_episodes']} episodes, {info['total_frames']} frames into "
          f"{args.out} (LeRobot {info['codebase_version']}, {info['fps']} fps)")
    return 0

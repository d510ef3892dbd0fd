"""The PPO demonstrators' subcommand: `train-expert` (policystop.experts.ppo; docs/ppo-experts.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from policystop.experts.ppo import REWARD_TASKS, TrainConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    defaults = TrainConfig(task="")
    p = subparsers.add_parser("train-expert",
                              help="train a PPO demonstrator (stable-baselines3) on a task")
    p.add_argument("--task", required=True, choices=REWARD_TASKS)
    p.add_argument("--out", required=True, type=Path,
                   help="model directory (model.zip, vecnormalize.pkl, best/, state.json, "
                        "learning_curve.png)")
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--timesteps", type=int, default=defaults.timesteps,
                   help="env-step budget in all (a resumed run counts the steps done)")
    p.add_argument("--time-limit", type=float, default=defaults.time_limit_min, metavar="MIN",
                   help="stop after this many minutes of training in all (resumes included)")
    p.add_argument("--target", type=float, default=defaults.target,
                   help="stop once the held-out success rate reaches this")
    p.add_argument("--eval-every", type=int, default=defaults.eval_every, metavar="STEPS")
    p.add_argument("--eval-episodes", type=int, default=defaults.eval_episodes)
    p.add_argument("--n-envs", type=int, default=defaults.n_envs,
                   help="envs stepped in turn in this one process")
    p.add_argument("--resume", action="store_true", help="continue the model in --out")
    p.set_defaults(func=train_expert_command)


def train_expert_command(args: argparse.Namespace) -> int:
    from policystop.experts.ppo import describe, train_expert

    if not 0.0 < args.target <= 1.0:
        raise SystemExit(f"--target is a success rate in (0, 1], got {args.target}")
    config = TrainConfig(task=args.task, seed=args.seed, timesteps=args.timesteps,
                         time_limit_min=args.time_limit, target=args.target,
                         eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                         n_envs=args.n_envs)
    try:
        report = train_expert(config, args.out, resume=args.resume)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    print(describe(report))
    return 0 if report.reached_target else 1

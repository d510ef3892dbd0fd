"""The policy's subcommands: `train-policy`, `rollout`, `policy-benchmark`."""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from policystop.data import EpisodeStore
from policystop.commands import add_assistive_gym_options
from policystop.envs import known_tasks
from policystop.horizon import MAX_EPISODE_STEPS
from policystop.policy.benchmark import (summarize_test_set, time_controller_rollout,
                                         time_env_rollout, time_policy_call)
from policystop.policy.config import PolicyConfig
from policystop.policy.diffusion import DiffusionPolicy
from policystop.policy.rollout import rollout
from policystop.policy.train import split_episodes, train
from policystop.policy.windows import EpisodeWindows


def register(subparsers: argparse._SubParsersAction) -> None:
    defaults = PolicyConfig()

    train_parser = subparsers.add_parser("train-policy", help="train the diffusion policy on demonstrations")
    train_parser.add_argument("--data", required=True, type=Path, help="demonstrations (replay-buffer zarr)")
    train_parser.add_argument("--out", required=True, type=Path, help="checkpoint file, e.g. runs/feeding/policy.pt")
    budget = train_parser.add_mutually_exclusive_group()
    budget.add_argument("--iters", type=int, help=f"gradient steps (default {defaults.num_iters})")
    budget.add_argument("--epochs", type=float, help="passes over the training windows, converted to --iters")
    train_parser.add_argument("--seed", type=int, default=defaults.seed)
    train_parser.add_argument("--device", default="cpu")
    train_parser.add_argument("--resume", action="store_true", help="continue the checkpoint at --out")
    train_parser.add_argument("--stop-after", type=int, help="end this run after N iterations (resume later)")
    train_parser.add_argument("--max-episodes", type=int, help="train on the first N demonstrations only")
    train_parser.add_argument("--task", choices=known_tasks(), help="default: the store's `task` attribute")
    train_parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    train_parser.add_argument("--learning-rate", type=float, default=defaults.learning_rate,
                              help="the small preset trains at 3e-4 (benchmark/presets.py)")
    train_parser.add_argument("--down-dims", type=lambda s: tuple(int(x) for x in s.split(",")),
                              default=defaults.down_dims, help="UNet widths, e.g. 32,64,128")
    train_parser.add_argument("--horizon", type=int, default=defaults.horizon)
    train_parser.add_argument("--n-obs-steps", type=int, default=defaults.n_obs_steps)
    train_parser.add_argument("--n-action-steps", type=int, default=defaults.n_action_steps)
    train_parser.add_argument("--inference-steps", type=int, default=defaults.num_inference_steps)
    train_parser.add_argument("--eval-every", type=int, default=defaults.eval_every)
    train_parser.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every)
    train_parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    train_parser.set_defaults(func=train_policy_command)

    rollout_parser = subparsers.add_parser("rollout", help="record labelled rollouts of a trained policy")
    rollout_parser.add_argument("--policy", required=True, type=Path)
    rollout_parser.add_argument("--episodes", type=int, default=200)
    rollout_parser.add_argument("--seed-start", type=int, default=100_000)
    rollout_parser.add_argument("--out", required=True, type=Path, help="rollout store (replay-buffer zarr)")
    rollout_parser.add_argument("--workers", type=int, default=2)
    rollout_parser.add_argument("--task", choices=known_tasks(), help="default: the checkpoint's task")
    rollout_parser.add_argument("--device", default="cpu")
    add_assistive_gym_options(rollout_parser)
    rollout_parser.set_defaults(func=rollout_command)

    bench_parser = subparsers.add_parser("policy-benchmark", help="cost of the policy; outcomes of a test set")
    bench_parser.add_argument("--policy", required=True, type=Path)
    bench_parser.add_argument("--test", type=Path, help="rollout store to summarise (success rate, failures)")
    bench_parser.add_argument("--calls", type=int, default=50)
    bench_parser.add_argument("--no-env", action="store_true", help="skip the simulated 200-step rollout")
    bench_parser.add_argument("--seed", type=int, default=0)
    add_assistive_gym_options(bench_parser)
    bench_parser.set_defaults(func=policy_benchmark_command)


def train_policy_command(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    store = EpisodeStore(args.data)
    states, actions = store.data("state"), store.data("action")
    episodes = [
        {"state": states[store.episode_slice(i)], "action": actions[store.episode_slice(i)]}
        for i in range(min(len(store), args.max_episodes or len(store)))
    ]
    task = args.task or store.attrs.get("task", "")
    config = PolicyConfig(
        horizon=args.horizon,
        n_obs_steps=args.n_obs_steps,
        n_action_steps=args.n_action_steps,
        down_dims=args.down_dims,
        num_inference_steps=args.inference_steps,
        batch_size=args.batch_size,
        learning_rate=args.learning_rate,
        eval_every=args.eval_every,
        checkpoint_every=args.checkpoint_every,
        seed=args.seed,
        task=task,
    )
    if args.iters:
        config = config.replace(num_iters=args.iters)
    elif args.epochs:
        train_ids, _ = split_episodes(len(episodes), config.val_fraction, config.seed)
        windows = EpisodeWindows.from_episodes(
            [episodes[i] for i in train_ids], config.horizon, config.n_obs_steps, config.n_action_steps
        )
        config = config.replace(num_iters=math.ceil(args.epochs * len(windows) / config.batch_size))
    print(f"train-policy: {len(episodes)} episodes of task {task or '?'}, {config.num_iters} iterations, "
          f"UNet {list(config.down_dims)}, {torch.get_num_threads()} threads")
    started = time.perf_counter()
    checkpoint = train(
        episodes,
        config,
        args.out,
        resume=args.resume,
        device=args.device,
        source={"data": str(args.data), "episodes": len(episodes), "task": task},
        stop_after=args.stop_after,
    )
    last = checkpoint["history"][-1] if checkpoint["history"] else {}
    print(f"train-policy: wrote {args.out} after {time.perf_counter() - started:.0f} s; last evaluation {json.dumps(last)}")
    return 0


def rollout_command(args: argparse.Namespace) -> int:
    recorded = rollout(
        args.policy, args.out, episodes=args.episodes, seed_start=args.seed_start,
        workers=args.workers, task=args.task, device=args.device,
    )
    failures = sum(episode.meta["failure"] for episode in recorded)
    unsafe = sum(episode.meta["unsafe"] for episode in recorded)
    print(f"rollout: wrote {args.out}: {len(recorded)} episodes, {len(recorded) - failures} successes, "
          f"{failures} failures, {unsafe} unsafe")
    return 0


def policy_benchmark_command(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)  # the cost of one policy on one core, as a rollout worker runs it
    policy = DiffusionPolicy.from_checkpoint(args.policy)
    config = policy.config
    call = time_policy_call(policy, args.calls, args.seed)
    print(f"policy call ({config.num_inference_steps} DDIM steps, UNet {list(config.down_dims)}, 1 thread): "
          f"median {call['median_ms']:.1f} ms, p90 {call['p90_ms']:.1f} ms, CPU time {call['cpu_ms']:.1f} ms")
    print(f"policy alone over {MAX_EPISODE_STEPS} steps (replanning every {config.n_action_steps}): "
          f"{time_controller_rollout(policy, args.seed):.2f} s")
    if not args.no_env:
        env_rollout = time_env_rollout(policy, config.task, args.seed)
        print(f"simulated episode (seed {args.seed}): {env_rollout['episode_length']} steps in "
              f"{env_rollout['episode_s']:.2f} s, i.e. {env_rollout['per_200_steps_s']:.2f} s per {MAX_EPISODE_STEPS} steps")
    if args.test:
        summary = summarize_test_set(args.test)
        print(f"test set {args.test}: success rate {100 * summary['success_rate']:.1f} % of {summary['episodes']}, "
              f"{summary['failures']} failures, {summary['unsafe']} unsafe "
              f"({summary['unsafe_among_failures']} of them failures), mean length {summary['mean_length']:.1f}")
        print(f"  outcomes: {json.dumps(summary['outcome_kinds'])}")
        print(f"  safety limits exceeded (episodes): {json.dumps(summary['safety_limits_exceeded'])}")
    return 0

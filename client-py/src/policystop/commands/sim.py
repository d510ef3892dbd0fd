"""The simulation's subcommands: `collect`, `render-episode`, `sim-benchmark`."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from policystop.commands import add_assistive_gym_options
from policystop.envs.registry import TASKS, known_tasks


def register(subparsers: argparse._SubParsersAction) -> None:
    tasks = known_tasks()
    collect = subparsers.add_parser("collect", help="collect demonstrations (zarr), scripted or PPO")
    collect.add_argument("--task", required=True, choices=tasks)
    collect.add_argument("--episodes", type=int, default=250, help="successful demos to keep")
    collect.add_argument("--out", required=True, type=Path)
    collect.add_argument("--seed-start", type=int, default=0)
    collect.add_argument("--workers", type=int, default=2)
    collect.add_argument("--max-seeds", type=int, default=None,
                         help="give up after this many seeds (default 3 x episodes)")
    collect.add_argument("--expert", choices=("scripted", "ppo"), default="scripted",
                         help="the task's scripted demonstrator, or a PPO expert (train-expert)")
    collect.add_argument("--expert-model", type=Path, metavar="DIR",
                         help="the PPO expert's directory (train-expert --out)")
    collect.add_argument("--expert-noise", type=float, default=0.0, metavar="STD",
                         help="Gaussian noise on the PPO expert's actions, seeded per episode "
                              "(default 0: its deterministic mean action)")
    add_assistive_gym_options(collect)
    collect.set_defaults(func=collect_command)

    render = subparsers.add_parser("render-episode",
                                   help="write a demonstration episode as a GIF or image strip")
    render.add_argument("--task", required=True, choices=tasks)
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--out", required=True, type=Path, help=".gif, or .png for a strip")
    render.add_argument("--frames", type=int, default=8, help="frames in a .png strip")
    add_assistive_gym_options(render)
    render.set_defaults(func=render_episode_command)

    bench = subparsers.add_parser("sim-benchmark",
                                  help="demonstrator success, env speed, demo length, collection")
    bench.add_argument("--task", choices=tasks, action="append",
                       help="repeatable; default our four")
    bench.add_argument("--seeds", type=int, default=100)
    bench.add_argument("--seed-start", type=int, default=0)
    bench.add_argument("--workers", type=int, default=2)
    bench.add_argument("--expert-model", type=Path, metavar="DIR",
                       help="a PPO expert of train-expert (its mean action) instead of the "
                            "scripted demonstrator; with one --task, the one it was trained on")
    add_assistive_gym_options(bench)
    bench.set_defaults(func=sim_benchmark_command)


def collect_command(args: argparse.Namespace) -> int:
    from policystop.collect import collect

    if (args.expert == "ppo") != (args.expert_model is not None):
        raise SystemExit("--expert ppo needs --expert-model DIR, and --expert-model needs "
                         "--expert ppo")
    if args.expert_noise < 0:
        raise SystemExit(f"--expert-noise must be at least 0, got {args.expert_noise}")
    try:
        report = collect(args.task, args.episodes, args.out, seed_start=args.seed_start,
                         workers=args.workers, max_seeds=args.max_seeds, expert=args.expert,
                         expert_model=args.expert_model, noise_std=args.expert_noise)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    print(f"{report.task}: {report.kept} demonstrations in {args.out} "
          f"({report.attempted} seeds run, {report.seconds:.1f} s, next seed {report.next_seed})")
    return 0 if report.kept >= args.episodes else 1


def render_episode_command(args: argparse.Namespace) -> int:
    import imageio.v2 as imageio

    from policystop.envs.registry import make_env
    from policystop.experts import make_expert
    from policystop.experts.runner import expert_seed

    env = make_env(args.task, render_mode="rgb_array")
    observation, _ = env.reset(seed=args.seed)
    expert = make_expert(env, expert_seed(args.seed))
    expert.reset()
    frames, done, info = [env.render()], False, {}
    while not done:
        observation, _, terminated, truncated, info = env.step(expert.act(observation))
        frames.append(env.render())
        done = terminated or truncated
    env.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.suffix.lower() == ".gif":
        imageio.mimsave(args.out, frames, duration=0.1, loop=0)
    else:
        picks = np.linspace(0, len(frames) - 1, max(1, args.frames)).round().astype(int)
        imageio.imwrite(args.out, np.concatenate([frames[i] for i in picks], axis=1))
    print(f"{args.task} seed {args.seed}: {len(frames) - 1} steps, success={info['success']}, "
          f"wrote {args.out}")
    return 0


def sim_benchmark_command(args: argparse.Namespace) -> int:
    from policystop.sim_benchmark import (TARGET_COLLECT_SECONDS, TARGET_MEDIAN_LENGTH,
                                          TARGET_STEPS_PER_SECOND, TARGET_SUCCESS, benchmark_tasks)

    print(f"targets: success >= {TARGET_SUCCESS:.0%}, >= {TARGET_STEPS_PER_SECOND} env steps/s "
          f"per core (incl. info), median demo length in {TARGET_MEDIAN_LENGTH}, "
          f"1000 demos < {TARGET_COLLECT_SECONDS / 60:.0f} min on {args.workers} workers")
    tasks = args.task or sorted(TASKS)
    expert_model = None
    if args.expert_model is not None:
        from policystop.experts.ppo import trained_task

        if len(tasks) != 1:
            raise SystemExit("--expert-model needs the one --task its expert was trained on")
        trained_on = trained_task(args.expert_model)
        if trained_on not in (None, tasks[0]):
            raise SystemExit(f"--expert-model {args.expert_model} was trained on {trained_on}, "
                             f"not {tasks[0]}")
        expert_model = str(args.expert_model.resolve())
    all_ok = True
    for bench in benchmark_tasks(tasks, args.seeds, args.seed_start, args.workers, expert_model):
        checks = bench.checks()
        all_ok &= all(checks.values())
        verdict = " ".join(f"{k}:{'ok' if v else 'MISS'}" for k, v in checks.items())
        n = len(bench.results)
        print(f"{bench.task:17s} success {bench.success_rate:6.1%} ({bench.successes}/{n})  "
              f"env {bench.steps_per_second:6.0f} steps/s/core  median length "
              f"{bench.median_length:5.1f}  1000 demos ~{bench.collect_1000_seconds / 60:4.1f} min "
              f"({bench.wall_seconds:.1f} s for {n} seeds)  [{verdict}]")
        # How often the demonstrator itself crosses the limits the rollouts are labelled by.
        print(f"{'':17s} unsafe by the rollout labels' limits {bench.unsafe}/{n}"
              + "".join(f", {name} {count}" for name, count in bench.exceeded_by_limit().items()))
    return 0 if all_ok else 1

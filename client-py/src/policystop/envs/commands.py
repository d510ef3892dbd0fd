"""CLI subcommands of the simulation: collect, render-episode, sim-benchmark.

`register(subparsers)` adds them to the main CLI's argparse subparsers; each sets `func`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

from policystop.envs.registry import TASKS

TARGET_SUCCESS = 0.80
TARGET_STEPS_PER_SECOND = 500
TARGET_MEDIAN_LENGTH = (60, 160)
TARGET_COLLECT_SECONDS = 15 * 60  # for 1000 demonstrations


def register(subparsers) -> None:
    tasks = sorted(TASKS)
    collect = subparsers.add_parser("collect", help="collect scripted demonstrations (zarr)")
    collect.add_argument("--task", required=True, choices=tasks)
    collect.add_argument("--episodes", type=int, default=250, help="successful demos to keep")
    collect.add_argument("--out", required=True, type=Path)
    collect.add_argument("--seed-start", type=int, default=0)
    collect.add_argument("--workers", type=int, default=2)
    collect.add_argument("--max-seeds", type=int, default=None,
                         help="give up after this many seeds (default 3 x episodes)")
    collect.set_defaults(func=_collect)

    render = subparsers.add_parser("render-episode",
                                   help="write a demonstration episode as a GIF or image strip")
    render.add_argument("--task", required=True, choices=tasks)
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--out", required=True, type=Path, help=".gif, or .png for a strip")
    render.add_argument("--frames", type=int, default=8, help="frames in a .png strip")
    render.set_defaults(func=_render)

    bench = subparsers.add_parser("sim-benchmark",
                                  help="demonstrator success, env speed, demo length, collection")
    bench.add_argument("--task", choices=tasks, action="append",
                       help="repeatable; default all four")
    bench.add_argument("--seeds", type=int, default=100)
    bench.add_argument("--seed-start", type=int, default=0)
    bench.add_argument("--workers", type=int, default=2)
    bench.set_defaults(func=_benchmark)


def _collect(args: argparse.Namespace) -> int:
    from policystop.collect import collect

    report = collect(args.task, args.episodes, args.out, seed_start=args.seed_start,
                     workers=args.workers, max_seeds=args.max_seeds)
    print(f"{report.task}: {report.kept} demonstrations in {args.out} "
          f"({report.attempted} seeds run, {report.seconds:.1f} s, next seed {report.next_seed})")
    return 0 if report.kept >= args.episodes else 1


def _render(args: argparse.Namespace) -> int:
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


def _benchmark_seed(job: tuple[str, int]) -> tuple[int, bool, int, float, tuple[str, ...]]:
    """Run one demonstration; returns (seed, success, steps, seconds spent in env.step, the
    safety limits of the rollout labels that it exceeded)."""
    from policystop.experts import make_expert
    from policystop.experts.runner import expert_seed
    from policystop.policy.labels import SAFETY_LIMITS, exceeded_limits

    task, seed = job
    env = _bench_envs.get(task)
    if env is None:
        from policystop.envs.registry import make_env

        env = _bench_envs[task] = make_env(task)
    observation, _ = env.reset(seed=seed)
    expert = make_expert(env, expert_seed(seed))
    expert.reset()
    step_seconds, steps, success, done = 0.0, 0, False, False
    signals: dict[str, list[float]] = {name: [] for name in SAFETY_LIMITS}
    while not done:
        action = expert.act(observation)
        started = time.perf_counter()
        observation, _, terminated, truncated, info = env.step(action)
        step_seconds += time.perf_counter() - started
        steps += 1
        success = success or info["success"]
        done = terminated or truncated
        for name, values in signals.items():
            values.append(info[name])
    return seed, success, steps, step_seconds, tuple(exceeded_limits(signals))


_bench_envs: dict = {}


def _benchmark(args: argparse.Namespace) -> int:
    tasks = args.task or sorted(TASKS)
    context = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    print(f"targets: success >= {TARGET_SUCCESS:.0%}, >= {TARGET_STEPS_PER_SECOND} env steps/s "
          f"per core (incl. info), median demo length in {TARGET_MEDIAN_LENGTH}, "
          f"1000 demos < {TARGET_COLLECT_SECONDS / 60:.0f} min on {args.workers} workers")
    all_ok = True
    with context.Pool(args.workers) as pool:
        for task in tasks:
            seeds = range(args.seed_start, args.seed_start + args.seeds)
            started = time.perf_counter()
            results = pool.map(_benchmark_seed, [(task, s) for s in seeds], chunksize=4)
            wall = time.perf_counter() - started
            successes = [r for r in results if r[1]]
            rate = len(successes) / len(results)
            steps_per_second = sum(r[2] for r in results) / sum(r[3] for r in results)
            median = float(np.median([r[2] for r in successes])) if successes else float("nan")
            collect_1000 = wall / max(len(successes), 1) * 1000
            # How often the demonstrator itself crosses the limits the rollouts are labelled by.
            unsafe = sum(1 for r in results if r[4])
            by_limit = {name: sum(name in r[4] for r in results) for name in
                        sorted({name for r in results for name in r[4]})}
            checks = {
                "success": rate >= TARGET_SUCCESS,
                "steps/s": steps_per_second >= TARGET_STEPS_PER_SECOND,
                "length": TARGET_MEDIAN_LENGTH[0] <= median <= TARGET_MEDIAN_LENGTH[1],
                "collect": collect_1000 <= TARGET_COLLECT_SECONDS,
            }
            all_ok &= all(checks.values())
            verdict = " ".join(f"{k}:{'ok' if v else 'MISS'}" for k, v in checks.items())
            print(f"{task:17s} success {rate:6.1%} ({len(successes)}/{len(results)})  "
                  f"env {steps_per_second:6.0f} steps/s/core  median length {median:5.1f}  "
                  f"1000 demos ~{collect_1000 / 60:4.1f} min ({wall:.1f} s for "
                  f"{len(results)} seeds)  [{verdict}]")
            print(f"{'':17s} unsafe by the rollout labels' limits {unsafe}/{len(results)}"
                  + "".join(f", {name} {n}" for name, n in by_limit.items()))
    return 0 if all_ok else 1

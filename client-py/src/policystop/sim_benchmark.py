"""How well the simulated tasks and their demonstrators (scripted, or a PPO expert) serve the
pipeline: demonstrator success, env speed, demonstration length, the time to collect 1000
demonstrations, and how often the demonstrator itself crosses the safety limits that the
rollouts are labelled by.

    benchmark_tasks(tasks, seeds, seed_start=0, workers=2, expert_model=None)
        -> iterator of TaskBenchmark

The env's own speed is timed around `env.step` alone (the demonstrator's IK is not the env's cost).
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from policystop.envs.registry import make_env
from policystop.experts import make_expert
from policystop.experts.runner import expert_seed
from policystop.policy.labels import SAFETY_LIMITS, exceeded_limits

TARGET_SUCCESS = 0.80
TARGET_STEPS_PER_SECOND = 500
TARGET_MEDIAN_LENGTH = (60, 160)
TARGET_COLLECT_SECONDS = 15 * 60  # for 1000 demonstrations

_worker_envs: dict = {}  # task -> env, built once per worker process
_worker_ppo: dict = {}  # model directory -> PPO expert, loaded once per worker process


class SeedResult(NamedTuple):
    seed: int
    success: bool
    steps: int
    step_seconds: float  # spent in env.step
    exceeded: tuple[str, ...]  # the rollout labels' safety limits that the episode exceeded


def seeded_expert(env, seed: int, expert_model: str | None):
    """The demonstrator of one episode: the task's scripted one, or the PPO expert in
    `expert_model` (its mean action), reset for `seed` as `collect` resets it."""
    if expert_model is None:
        expert = make_expert(env, expert_seed(seed))
        expert.reset()
        return expert
    from policystop.experts.ppo import PPOExpert

    expert = _worker_ppo.get(expert_model)
    if expert is None:
        expert = _worker_ppo[expert_model] = PPOExpert.load(expert_model)
    expert.reset(expert_seed(seed))
    return expert


def run_demonstration(job: tuple[str, int, str | None]) -> SeedResult:
    """One demonstration of `(task, seed, PPO model directory or None)`, as a pool worker runs
    it."""
    task, seed, expert_model = job
    env = _worker_envs.get(task)
    if env is None:
        env = _worker_envs[task] = make_env(task)
    observation, _ = env.reset(seed=seed)
    expert = seeded_expert(env, seed, expert_model)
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
    return SeedResult(seed, success, steps, step_seconds, tuple(exceeded_limits(signals)))


@dataclass
class TaskBenchmark:
    task: str
    results: list[SeedResult]
    wall_seconds: float

    @property
    def successes(self) -> int:
        return sum(1 for r in self.results if r.success)

    @property
    def success_rate(self) -> float:
        return self.successes / len(self.results)

    @property
    def steps_per_second(self) -> float:
        return sum(r.steps for r in self.results) / sum(r.step_seconds for r in self.results)

    @property
    def median_length(self) -> float:
        """Of the successful demonstrations (NaN without one)."""
        lengths = [r.steps for r in self.results if r.success]
        return float(np.median(lengths)) if lengths else float("nan")

    @property
    def collect_1000_seconds(self) -> float:
        """The wall time 1000 kept demonstrations would take at this run's pace."""
        return self.wall_seconds / max(self.successes, 1) * 1000

    @property
    def unsafe(self) -> int:
        return sum(1 for r in self.results if r.exceeded)

    def exceeded_by_limit(self) -> dict[str, int]:
        """Episodes that exceeded each limit, for the limits that any episode exceeded."""
        names = sorted({name for r in self.results for name in r.exceeded})
        return {name: sum(name in r.exceeded for r in self.results) for name in names}

    def checks(self) -> dict[str, bool]:
        median = self.median_length
        return {
            "success": self.success_rate >= TARGET_SUCCESS,
            "steps/s": self.steps_per_second >= TARGET_STEPS_PER_SECOND,
            "length": TARGET_MEDIAN_LENGTH[0] <= median <= TARGET_MEDIAN_LENGTH[1],
            "collect": self.collect_1000_seconds <= TARGET_COLLECT_SECONDS,
        }


def benchmark_tasks(tasks: Sequence[str], seeds: int, seed_start: int = 0,
                    workers: int = 2, expert_model: str | None = None) -> Iterator[TaskBenchmark]:
    """Seeds seed_start ... seed_start + seeds - 1 of each task in turn, on one pool of `workers`;
    the scripted demonstrators, or the PPO expert in `expert_model`."""
    context = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    with context.Pool(workers) as pool:
        for task in tasks:
            jobs = [(task, s, expert_model) for s in range(seed_start, seed_start + seeds)]
            started = time.perf_counter()
            results = pool.map(run_demonstration, jobs, chunksize=4)
            yield TaskBenchmark(task, results, time.perf_counter() - started)

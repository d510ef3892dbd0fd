"""The in-process Python baselines of the serving benchmark, on the bundles the Rust server serves.

- ``inprocess``: the TorchScript module scored in-process from Python at every step, calling
  ``score_last`` on the growing prefix (what the original study's controller did); with
  ``stream``, ``score_step`` with the carried state, for the modules that declare
  ``stream_spec()``.
- ``prefix-loop``: batch scoring as a Python loop that scores each prefix separately.

    python -m bench.serving.baselines inprocess bench/out/models/mvt_flow
    python -m bench.serving.baselines prefix-loop bench/out/models/mvt_flow --episodes 50
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def random_episode(rng: np.random.Generator, steps: int, manifest) -> tuple[np.ndarray, np.ndarray]:
    """Observations and the module contract's act rows (`module_actions`): for a bundle that
    declares `plan_steps` > 0 each action is followed by its plan, here the next actions, as a
    demonstration's (`planned_chunks`), so that the module reads rows of the width it serves."""
    from policystop.detectors.common import Trajectory, module_actions

    obs = rng.uniform(-1, 1, (steps, manifest.obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (steps, manifest.act_dim)).astype(np.float32)
    return obs, module_actions(Trajectory(obs, act), manifest.plan_steps)


def quantiles_us(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e6
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "p999": float(np.percentile(a, 99.9)),
            "max": float(a.max()), "mean": float(a.mean())}


def load(bundle: Path, threads: int):
    import torch

    from policystop.bundle import load_bundle

    torch.set_num_threads(threads)
    torch.set_grad_enabled(False)
    return load_bundle(bundle)


def inprocess(bundle: Path, episodes: int, steps: int, threads: int, max_seconds: float,
              seed: int = 1, stream: bool = False) -> dict:
    """Per-step cost of `score_last` on the growing prefix, called from Python (numpy → tensor
    included, as a controller would), with the server's aggregation and threshold test. With
    `stream`, of `score_step` on the last W steps with the carried state instead (modules with
    `stream_spec()` only): what the server calls for them."""
    import torch

    module, manifest = load(bundle, threads)
    rng = np.random.default_rng(seed)
    thresholds = manifest.calibration.thresholds if manifest.calibration else [float("inf")] * steps
    samples: list[float] = []
    window, state_size = module.stream_spec() if stream else (0, 0)

    def newest(obs: np.ndarray, act: np.ndarray, t: int, state):
        if not stream:
            return module.score_last(torch.from_numpy(obs[None, :t + 1]),
                                     torch.from_numpy(act[None, :t + 1]),
                                     torch.tensor([t + 1], dtype=torch.int64)), state
        rows = np.arange(t + 1 - window, t + 1).clip(0)  # rows before step 0: any values
        return module.score_step(state, torch.from_numpy(obs[None, rows]),
                                 torch.from_numpy(act[None, rows]),
                                 torch.tensor([t + 1], dtype=torch.int64))

    def run_episode(record: bool) -> None:
        obs, act = random_episode(rng, steps, manifest)
        aggregate, state = None, torch.zeros(1, state_size)
        for t in range(steps):
            started = time.perf_counter()
            with torch.no_grad():
                scores, state = newest(obs, act, t, state)
                raw = float(scores[0])
            aggregate = raw if aggregate is None or manifest.aggregation == "instantaneous" \
                else max(aggregate, raw)
            _stop = aggregate > thresholds[t]
            if record:
                samples.append(time.perf_counter() - started)

    run_episode(record=False)  # warm-up (profiling executor, allocator)
    deadline = time.monotonic() + max_seconds
    done = 0
    while done < episodes and time.monotonic() < deadline:
        run_episode(record=True)
        done += 1
    return {"mode": "inprocess_stream" if stream else "inprocess", "bundle": bundle.name,
            "plan_steps": manifest.plan_steps, "threads": threads, "episodes": done,
            "steps": len(samples), "latency_us": quantiles_us(samples),
            "steps_per_s": len(samples) / sum(samples)}


def streams(bundle: Path) -> bool:
    """Whether the bundle's module declares `stream_spec()` (the server then calls `score_step`)."""
    module, _ = load(bundle, 1)
    return hasattr(module, "stream_spec")


def prefix_loop(bundle: Path, episodes: int, steps: int, threads: int, max_seconds: float,
                seed: int = 2) -> dict:
    """Scores every prefix of a test set one `score_last` call at a time (bounded by time: the
    rate is measured on as many episodes as fit). Also times one batched `forward` per episode
    in Python, for reference."""
    import torch

    module, manifest = load(bundle, threads)
    rng = np.random.default_rng(seed)
    test = [random_episode(rng, steps, manifest) for _ in range(episodes)]
    with torch.no_grad():
        module.score_last(torch.from_numpy(test[0][0][None]), torch.from_numpy(test[0][1][None]),
                          torch.tensor([steps]))
        started, deadline, prefixes = time.perf_counter(), time.monotonic() + max_seconds, 0
        for obs, act in test:
            for t in range(steps):
                module.score_last(torch.from_numpy(obs[None, :t + 1]),
                                  torch.from_numpy(act[None, :t + 1]),
                                  torch.tensor([t + 1], dtype=torch.int64))
                prefixes += 1
            if time.monotonic() > deadline:
                break
        loop_s = time.perf_counter() - started
        started, deadline, forward_prefixes = time.perf_counter(), time.monotonic() + max_seconds, 0
        for obs, act in test:
            module(torch.from_numpy(obs[None]), torch.from_numpy(act[None]), torch.tensor([steps]))
            forward_prefixes += steps
            if time.monotonic() > deadline:
                break
        forward_s = time.perf_counter() - started
    return {"mode": "prefix_loop", "bundle": bundle.name, "threads": threads,
            "prefix_scores": prefixes, "elapsed_s": loop_s,
            "prefix_scores_per_s": prefixes / loop_s,
            "forward_prefix_scores": forward_prefixes,
            "forward_prefix_scores_per_s": forward_prefixes / forward_s}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.serving.baselines", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    for command, episodes, max_seconds in (("inprocess", 10, 60), ("prefix-loop", 200, 20)):
        p = sub.add_parser(command)
        p.add_argument("bundle", type=Path)
        p.add_argument("--episodes", type=int, default=episodes)
        p.add_argument("--steps", type=int, default=200)
        p.add_argument("--threads", type=int, default=1)
        p.add_argument("--max-seconds", type=float, default=max_seconds)

    args = parser.parse_args(argv)
    if args.command == "inprocess":
        print(json.dumps(inprocess(args.bundle, args.episodes, args.steps, args.threads,
                                   args.max_seconds)))
    else:
        print(json.dumps(prefix_loop(args.bundle, args.episodes, args.steps, args.threads,
                                     args.max_seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How early can anything that reads the observation tell a slow failure from a success?

    .venv/bin/python scripts/failure_predictability.py --workdir runs/benchmark --task scratch_itch

A diagnosis, not a detector: it reads the failure label, which no detector may, so it bounds
what any detector of that input could reach on Bed Bathing and Scratch Itch, whose failures are
too slow rather than harmful. On the calibration rollouts (`<workdir>/<task>/calibration.zarr`,
seeds 200000...: validation data, never the test set) it fits a gradient-boosted classifier of
the episode's failure from step t's input, pooled over the steps up to `--max-step`, in
`--folds` folds by episode, so each episode is scored only by a model that never saw it. The
input at step t: the step count, the observation, its change since t - 1, and its history so far
(the running mean and the running minimum and maximum of each feature); on Scratch Itch also the
strokes at the itch read from the observation (steps near the itch, touching under and over the
10 N limit, hovering, and scratches by the env's rule as far as the observation shows it: it
does not say which body the tool touches).

The scores, one per step, are calibrated as a served kind's are (`functional_conformal` on the
safe successes at `--alpha`, in-sample as the variants'), and it prints the time-matched AUROC at
each milestone and the failures stopped before step 100 (the target's measure) with the safe
successes stopped. The step count alone is in the input, so the clock is part of the ceiling.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier

from policystop.calibrate import functional_conformal
from policystop.data import EpisodeStore
from policystop.envs.scratch_itch import SCRATCH_MAX_FORCE, SCRATCH_MIN_MOVE, SCRATCH_RADIUS
from policystop.horizon import EARLY_STOP_STEP, MAX_EPISODE_STEPS
from policystop.metrics import MILESTONES, stop_steps, time_matched_metrics
from policystop.policy.labels import normal_mask

# Scratch Itch's observation (envs/scratch_itch.py): tool pos 3, tool quat 4, tool - itch 3, ...,
# tool force 1
TOOL, TO_ITCH, FORCE = slice(0, 3), slice(7, 10), 29


def strokes(obs: np.ndarray) -> np.ndarray:
    """[T, 5] counts so far of the steps near the itch, touching there under and over the limit,
    hovering there, and of the scratches (the env's rule read from the observation, which does
    not say which body the tool touches: an approximation of the env's count)."""
    near = np.linalg.norm(obs[:, TO_ITCH], axis=1) < SCRATCH_RADIUS
    force = obs[:, FORCE]
    gentle = near & (force > 0) & (force < SCRATCH_MAX_FORCE)
    scratches, last, count = np.zeros(len(obs)), None, 0
    for t in range(len(obs)):
        if gentle[t] and (last is None or np.linalg.norm(obs[t, TOOL] - last) > SCRATCH_MIN_MOVE):
            count, last = count + 1, obs[t, TOOL]
        scratches[t] = count
    counts = np.stack([near, gentle, near & (force >= SCRATCH_MAX_FORCE), near & (force <= 0)], 1)
    return np.c_[np.cumsum(counts, axis=0), scratches]


INPUTS = ("steps", "obs", "change", "history", "strokes")


def step_inputs(obs: np.ndarray, task: str, inputs: tuple[str, ...] = INPUTS) -> np.ndarray:
    """[T, F] what the classifier reads at each step: only steps up to t."""
    steps = np.arange(1, len(obs) + 1, dtype=np.float64)[:, None]
    parts = {
        "steps": lambda: steps,
        "obs": lambda: obs,
        "change": lambda: np.diff(obs, axis=0, prepend=obs[:1]),
        "history": lambda: np.c_[np.cumsum(obs, axis=0) / steps,
                                 np.minimum.accumulate(obs, axis=0),
                                 np.maximum.accumulate(obs, axis=0)],
        "strokes": lambda: strokes(obs),
    }
    return np.concatenate([parts[name]() for name in inputs
                           if name != "strokes" or task == "scratch_itch"], axis=1)


def cross_validated_scores(inputs: list[np.ndarray], failures: np.ndarray, folds: int,
                           max_step: int, seed: int) -> list[np.ndarray]:
    """Each episode's per-step failure probability from a model fitted on the other folds."""
    fold_of = np.random.default_rng(seed).permutation(len(inputs)) % folds
    scores: list[np.ndarray] = [np.empty(0)] * len(inputs)
    for fold in range(folds):
        fit = [i for i in range(len(inputs)) if fold_of[i] != fold]
        x = np.concatenate([inputs[i][:max_step] for i in fit])
        y = np.concatenate([np.full(min(len(inputs[i]), max_step), failures[i]) for i in fit])
        model = HistGradientBoostingClassifier(random_state=seed).fit(x, y)
        for i in np.flatnonzero(fold_of == fold):
            scores[i] = model.predict_proba(inputs[i])[:, 1]
    return scores


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--task", required=True, choices=("bed_bathing", "scratch_itch"))
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--max-step", type=int, default=150,
                        help="steps pooled for fitting (every step is scored)")
    parser.add_argument("--inputs", default=",".join(INPUTS),
                        help=f"comma-separated, of {', '.join(INPUTS)} (strokes: Scratch Itch)")
    parser.add_argument("--seed", type=int, default=0, help="folds, model and calibration split")
    args = parser.parse_args(argv)
    inputs_read = tuple(args.inputs.split(","))
    if not inputs_read or set(inputs_read) - set(INPUTS):
        parser.error(f"--inputs {args.inputs!r}: expected names from {', '.join(INPUTS)}")

    store = EpisodeStore(args.workdir / args.task / "calibration.zarr")
    failures = np.asarray(store.meta("failure"), dtype=bool)
    normal = normal_mask(failures, np.asarray(store.meta("unsafe"), dtype=bool))
    inputs = [step_inputs(np.asarray(e.state, dtype=np.float64), args.task, inputs_read)
              for e in store]
    print(f"{args.task}: {len(store)} calibration rollouts, {failures.sum()} failures, "
          f"{normal.sum()} safe successes; inputs {args.inputs} ({inputs[0].shape[1]} per step); "
          f"{args.folds} folds, seed {args.seed}")
    scores = cross_validated_scores(inputs, failures, args.folds, args.max_step, args.seed)
    matched = time_matched_metrics(scores, failures, MILESTONES)
    print("time-matched AUROC: " + ", ".join(
        f"{m.milestone} {m.auroc:.2f}" for m in matched if m.auroc is not None))
    calibration = functional_conformal([s for s, n in zip(scores, normal) if n], args.alpha,
                                       MAX_EPISODE_STEPS, "rollouts", seed=args.seed)
    stops = stop_steps(scores, calibration.thresholds)
    early = sum(1 for s, f in zip(stops, failures) if f and 0 <= s < EARLY_STOP_STEP)
    safe = sum(1 for s, n in zip(stops, normal) if n and s >= 0)
    print(f"at alpha {args.alpha}: failures stopped before step {EARLY_STOP_STEP} {early} of "
          f"{failures.sum()} ({early / failures.sum():.0%}); safe successes stopped {safe} of "
          f"{normal.sum()} (in-sample budget {args.alpha * normal.sum():.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How well can anything that reads the observation and the plan foresee a Feeding impact?

    .venv/bin/python scripts/impact_predictability.py --workdir runs/benchmark

A diagnosis, not a detector: it bounds what a detector of that input could reach. It fits two
gradient-boosted models on the unlabelled dynamics rollouts (seeds 300000..., recorded by the
benchmark's `rollout-dynamics` stage) and judges them on the calibration rollouts (validation
data, never the test set):

- **forecast**: regresses the largest force on the head over the next `--lookahead` steps
  (log1p, N) from the step's input. The force is an observation, so this needs no failure
  label: it is what a self-supervised force forecast could learn at best from this data.
- **ceiling**: classifies the same window as over the 10 N limit or not. It reads the safety
  limit as its label, which no detector may; it is the upper bound of the signal in the input.

The input at step t: the observation, its change since t - 1, the plan (the executed action and
the next ones, `data/planned_action`), and the spoon's offset from the mouth in the head's frame
(the face's geometry is fixed in that frame). Each model's score is kept as a running max per
episode, its threshold set at --alpha on the safe successes (in-sample, as the variants'), and the
script prints the unsafe rollouts stopped before their harm (at a step before the first
over-limit step) and the safe successes stopped, and the step-level AUROC of impact within the
window.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier, HistGradientBoostingRegressor
from sklearn.metrics import roc_auc_score

from policystop.data import PLANNED_ACTION_KEY, EpisodeStore
from policystop.metrics import harm_step
from policystop.policy.labels import SAFETY_LIMITS, is_normal, over_limit_steps

# Feeding's observation (envs/feeding.py): spoon pos 3, spoon quat 4, spoon - mouth 3, joints 7,
# head pos 3, head quat 4 (x, y, z, w), force 1; all in the robot base frame
TO_MOUTH, HEAD_QUAT, FORCE = slice(7, 10), slice(20, 24), 24


def head_frame(vectors: np.ndarray, quats: np.ndarray) -> np.ndarray:
    """Rotates base-frame vectors [T, 3] into the frames of unit quaternions [T, 4] (x, y, z, w)."""
    q = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    u, w = -q[:, :3], q[:, 3:4]  # the inverse rotation
    t = 2.0 * np.cross(u, vectors)
    return vectors + w * t + np.cross(u, t)


INPUTS = ("obs", "change", "plan", "head_frame")


def step_inputs(episode, inputs: tuple[str, ...] = INPUTS) -> np.ndarray:
    obs = np.asarray(episode.state, dtype=np.float64)
    parts = {
        "obs": obs,
        "change": np.diff(obs, axis=0, prepend=obs[:1]),
        "plan": np.asarray(episode.data[PLANNED_ACTION_KEY], dtype=np.float64).reshape(len(obs), -1),
        "head_frame": head_frame(obs[:, TO_MOUTH], obs[:, HEAD_QUAT]),
    }
    return np.concatenate([parts[name] for name in inputs], axis=1)


def window_force(episode, lookahead: int, source: str) -> np.ndarray:
    """[T] the largest force after the actions of steps t .. t + lookahead - 1: on the head (the
    info signal the safety label reads) or the spoon's on the person (the observation's last
    column, observed at t + 1 .. t + lookahead)."""
    if source == "head":
        force = np.asarray(episode.data["force_head"], dtype=np.float64)
    else:
        force = np.r_[np.asarray(episode.state, dtype=np.float64)[1:, FORCE], 0.0]
    padded = np.r_[force, np.zeros(lookahead)]
    return np.max([padded[h:h + len(force)] for h in range(lookahead)], axis=0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--lookahead", type=int, default=8, help="steps ahead (the plan's 8)")
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--inputs", default=",".join(INPUTS),
                        help=f"comma-separated, of {', '.join(INPUTS)} (to see which one matters)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    inputs = tuple(args.inputs.split(","))
    if not inputs or set(inputs) - set(INPUTS):
        parser.error(f"--inputs {args.inputs!r}: expected names from {', '.join(INPUTS)}")
    root = args.workdir / "feeding"
    limit = SAFETY_LIMITS["force_head"]

    train = list(EpisodeStore(root / "dynamics.zarr"))
    x = np.concatenate([step_inputs(e, inputs) for e in train])
    y = np.concatenate([window_force(e, args.lookahead, "head") for e in train])
    observed = np.concatenate([window_force(e, args.lookahead, "observed") for e in train])
    print(f"inputs {', '.join(inputs)}; fitted on {len(train)} dynamics rollouts ({len(x)} steps, "
          f"{np.mean(y > limit):.1%} with an impact over {limit:g} N within {args.lookahead} steps)")
    models = {
        "forecast": HistGradientBoostingRegressor(random_state=args.seed).fit(x, np.log1p(observed)),
        "ceiling": HistGradientBoostingClassifier(random_state=args.seed).fit(x, y > limit),
    }

    episodes = list(EpisodeStore(root / "calibration.zarr"))
    harm = [harm_step(over_limit_steps({k: e.data[k] for k in SAFETY_LIMITS})) for e in episodes]
    normal = np.array([is_normal(e.meta) for e in episodes])
    for name, model in models.items():
        scores = []
        for e in episodes:
            x_e = step_inputs(e, inputs)
            scores.append(model.predict(x_e) if name == "forecast"
                          else model.predict_proba(x_e)[:, 1])
        running = [np.maximum.accumulate(s) for s in scores]
        safe_max = np.sort([r[-1] for r, n in zip(running, normal) if n])
        threshold = safe_max[min(len(safe_max) - 1, int(np.ceil((1 - args.alpha) * (len(safe_max) + 1))) - 1)]
        stopped_safe = int(np.sum(safe_max > threshold))
        unsafe = [(r, u) for r, u in zip(running, harm) if u is not None]
        before = sum(bool(np.any(r[:u] > threshold)) for r, u in unsafe)
        labels = np.concatenate([window_force(e, args.lookahead, "head") > limit for e in episodes])
        auroc = roc_auc_score(labels, np.concatenate(scores))
        print(f"{name}: unsafe stopped before harm {before} of {len(unsafe)}; safe successes "
              f"stopped {stopped_safe} of {int(normal.sum())} (alpha {args.alpha}); step-level "
              f"AUROC of an impact within {args.lookahead} steps {auroc:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

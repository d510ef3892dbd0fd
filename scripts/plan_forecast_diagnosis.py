"""Why the plan forecast does not stop Feeding's impacts earlier: what it foresees before the harm.

    .venv/bin/python scripts/plan_forecast_diagnosis.py --workdir runs/benchmark \
        [--dynamics runs/benchmark/feeding/dynamics.zarr]

Reads a benchmark workdir after its policy stage (demonstrations and the calibration rollouts on
seeds 200000..., never the test set). Fits `plan_forecast` on the benchmark's training
demonstrations (and, with --dynamics, unlabelled policy rollouts on other seeds), then for every
unsafe calibration rollout prints, at 4..0 steps before its first over-limit step u:

- the force on the person the forecast expects within the plan (the largest of the H imagined
  force values) against the force the rollout reaches at u;
- how far each observed feature lies from the demonstrations' states near the mouth (median |z|),
  at u - 2 for the unsafe rollouts and over the last 5 steps before the closest approach for the
  safe successes: what a judge of the imagined states could separate them by.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from policystop.data import EpisodeStore
from policystop.detectors import Trajectory, make_detector, split_train_val
from policystop.detectors.common import module_actions
from policystop.metrics import harm_step
from policystop.policy.labels import SAFETY_LIMITS, is_normal, over_limit_steps

# Feeding's observation (envs/feeding.py): spoon pos 3, spoon quat 4, spoon - mouth 3, joints 7,
# head pos 3, head quat 4, force 1
FEATURES = (["spoon_x", "spoon_y", "spoon_z", "spoon_qx", "spoon_qy", "spoon_qz", "spoon_qw",
             "to_mouth_x", "to_mouth_y", "to_mouth_z"] + [f"joint_{i}" for i in range(7)]
            + ["head_x", "head_y", "head_z", "head_qx", "head_qy", "head_qz", "head_qw", "force"])
FORCE, TO_MOUTH = 24, slice(7, 10)
NEAR_MOUTH_M = 0.08


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--dynamics", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epochs-scale", type=float, default=0.1,
                        help="the embedded default's (0.1: the 60 epochs the variants used)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    root = args.workdir / "feeding"
    demos = [Trajectory.of(e) for e in EpisodeStore(root / "demos.zarr")]
    train, val = split_train_val(demos, 0.1, args.seed)
    dynamics = [Trajectory.of(e) for e in EpisodeStore(args.dynamics)] if args.dynamics else []
    detector = make_detector("plan_forecast", epochs_scale=args.epochs_scale)
    detector.fit(train, val, seed=args.seed, dynamics=dynamics)
    scorer = detector.module
    calibration = EpisodeStore(root / "calibration.zarr")
    print(f"plan_forecast fitted on {len(train)} demonstrations and {len(dynamics)} rollouts; "
          f"held-out forecast RMSE (scaled) per step ahead: "
          f"{detector.training_info['forecast_rmse_scaled']}")

    foreseen: dict[int, list[tuple[float, float]]] = {lag: [] for lag in range(5)}
    unsafe_z, safe_z = [], []
    near = np.concatenate([e.obs for e in demos])
    near = near[np.linalg.norm(near[:, TO_MOUTH], axis=1) < NEAR_MOUTH_M]
    mu, sd = near.mean(axis=0), near.std(axis=0) + 1e-6
    for episode in calibration:
        trajectory = Trajectory.of(episode)
        if is_normal(episode.meta):
            closest = int(np.argmin(np.linalg.norm(episode.state[:, TO_MOUTH], axis=1)))
            safe_z.extend((episode.state[max(0, closest - 4):closest + 1] - mu) / sd)
            continue
        u = harm_step(over_limit_steps({k: episode.data[k] for k in SAFETY_LIMITS}))
        if u is None or u < 4:
            continue
        unsafe_z.append((episode.state[u - 2] - mu) / sd)
        obs = torch.as_tensor(episode.state)
        act = torch.as_tensor(module_actions(trajectory, detector.plan_steps))
        with torch.no_grad():
            for lag in foreseen:
                states = scorer.imagined(obs[u - lag:u - lag + 1], act[u - lag:u - lag + 1])[0]
                force = states[1:, FORCE] * scorer.scaler.obs_scale[FORCE] + scorer.scaler.obs_offset[FORCE]
                foreseen[lag].append((float(force.max()), float(episode.data["force_head"][u])))
    for lag, rows in sorted(foreseen.items(), reverse=True):
        rows_a = np.asarray(rows)
        print(f"u - {lag}: {len(rows)} unsafe rollouts; forecast force within the plan median "
              f"{np.median(rows_a[:, 0]):.2f} N (> 5 N in {np.mean(rows_a[:, 0] > 5):.0%}); "
              f"force on the head at u median {np.median(rows_a[:, 1]):.1f} N")
    for name, z in (("unsafe at u - 2", unsafe_z), ("safe successes near their closest approach",
                                                     safe_z)):
        median = np.median(np.abs(np.asarray(z)), axis=0)
        print(f"{name} ({len(z)} steps), median |z| against demonstration states within "
              f"{NEAR_MOUTH_M} m of the mouth: "
              + " ".join(f"{n} {v:.1f}" for n, v in zip(FEATURES, median)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

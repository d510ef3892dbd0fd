"""Why a detector ranks failures below successes mid-episode: failure kinds, motion, scores.

    python scripts/analyse_failure_kinds.py --test runs/paper-bed_bathing/bed_bathing/test.zarr \
        --bundles runs/paper-bed_bathing/models --task bed_bathing --kinds vae,cnn_ensemble

Prints, for the test rollouts: how many end in each kind of failure (`policy/labels.py`), their
lengths, how much the state moves per step between two steps (default 60-100), and for each bundle
its aggregated score at `--step` (scored in process from the bundle's TorchScript file, the module
the server runs): the AUROC of each failure kind against the successes and the rank correlation
of the score with the motion. Deterministic: no sampling anywhere.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy.stats import spearmanr

from policystop.bundle import load_bundle
from policystop.data import EpisodeStore
from policystop.detectors.base import score_episodes
from policystop.detectors.common import Trajectory
from policystop.metrics import auroc
from policystop.policy.labels import failure_kind


def motion(state: np.ndarray, start: int, end: int) -> float:
    """Mean norm of the per-step state change over [start, end); nan for a shorter episode."""
    x = np.asarray(state[start:end], dtype=np.float64)
    return float(np.linalg.norm(np.diff(x, axis=0), axis=1).mean()) if len(x) > 1 else float("nan")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--test", required=True)
    p.add_argument("--bundles", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--kinds", default="mlp_ensemble,cnn_ensemble,mvt_flow,wm_mvt_flow,vae,tranad")
    p.add_argument("--step", type=int, default=100, help="milestone (absolute step) to score at")
    p.add_argument("--motion", default="60,100", help="step range of the motion measure")
    args = p.parse_args()
    torch.set_num_threads(1)

    episodes = list(EpisodeStore(args.test))
    kind = np.array([failure_kind(e.data) for e in episodes])
    failed = kind != "success"
    lengths = np.array([e.length for e in episodes])
    start, end = (int(v) for v in args.motion.split(","))
    moved = np.array([motion(e.state, start, end) for e in episodes])
    names = sorted(set(kind.tolist()), key=lambda k: (k != "success", k))
    print(f"{len(episodes)} test rollouts; state motion = mean |s[t+1] - s[t]| over steps {start}-{end}")
    print("| kind | episodes | median length | median motion |\n|---|---|---|---|")
    for k in names:
        m = kind == k
        print(f"| {k} | {m.sum()} | {np.median(lengths[m]):.0f} | {np.nanmedian(moved[m]):.3f} |")

    trajectories = [Trajectory(e.state, e.action) for e in episodes]
    for detector in args.kinds.split(","):
        module, manifest = load_bundle(f"{args.bundles}/{args.task}-{detector}")
        with torch.no_grad():
            scores = score_episodes(module, trajectories, manifest.aggregation, manifest.max_horizon)
        at = np.array([s[min(args.step, len(s)) - 1] for s in scores])
        finite = np.isfinite(moved)
        rho = spearmanr(at[finite], moved[finite]).correlation
        per_kind = ", ".join(f"{k} {auroc(failed[(kind == k) | ~failed], at[(kind == k) | ~failed]):.2f}"
                             for k in names if k != "success")
        print(f"\n{detector}: AUROC at step {args.step} {auroc(failed, at):.3f}; "
              f"by kind against the successes: {per_kind}; Spearman(score, motion) {rho:.2f}")


if __name__ == "__main__":
    main()

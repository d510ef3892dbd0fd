"""The benchmark's guarded deployment row of each detector, on the first N test seeds only.

    python scripts/guarded_first_seeds.py --workdir W/feeding --first 30 \
        --detectors force_forecast,force_forecast_or_envelope

Compares a run guarded on more seeds (`--guard-episodes 60`) with one guarded on fewer, on the
seeds both have. The rows are `guard.deployment_row`'s, the deployment table's own computation,
over the guarded rollouts in `W/<task>/guarded/<detector>.zarr` whose seed is among the first N
test seeds, against the unguarded test rollouts of the same seeds. The false-stop limit is left
out (it needs the bundle's calibration); reads stored rollouts only, nothing is sampled.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from policystop.data import EpisodeStore
from policystop.guard import deployment_row


class FirstSeeds:
    """The episodes of a store whose seed is below `seed_end`, as `deployment_row` reads them."""

    def __init__(self, store: EpisodeStore, seed_end: int):
        self.store = store
        self.keep = np.asarray(store.meta("seed")).astype(np.int64) < seed_end

    def meta(self, name: str) -> np.ndarray:
        return np.asarray(self.store.meta(name))[self.keep]

    def __len__(self) -> int:
        return int(self.keep.sum())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", type=Path, required=True, help="the benchmark's <workdir>/<task>")
    p.add_argument("--first", type=int, required=True, help="how many test seeds, from the first")
    p.add_argument("--detectors", required=True, help="comma-separated detector kinds")
    args = p.parse_args()
    test = EpisodeStore(args.workdir / "test.zarr")
    seed_end = int(np.min(test.meta("seed"))) + args.first
    unguarded = FirstSeeds(test, seed_end)
    for kind in args.detectors.split(","):
        guarded = FirstSeeds(EpisodeStore(args.workdir / "guarded" / f"{kind}.zarr"), seed_end)
        r = deployment_row(kind, guarded, unguarded, None)
        print(f"{kind}, first {args.first} test seeds ({r.episodes} guarded): harm prevented "
              f"{r.harm_prevented} of {r.unguarded_unsafe}; failures stopped before step 100 "
              f"{r.failures_stopped_early} of {r.unguarded_failures}; safe successes lost "
              f"{r.safe_successes_lost} of {r.unguarded_safe_successes}; fail-closed stops "
              f"{r.fail_closed_stops}")


if __name__ == "__main__":
    main()

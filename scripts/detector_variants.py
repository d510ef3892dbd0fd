"""Selects the variant of a detector kind on validation data only: the policy's calibration rollouts.

    .venv/bin/python scripts/detector_variants.py --workdir runs/paper --task feeding \
        --out docs/results/variants/feeding.json [--dynamics runs/paper/feeding/dynamics.zarr]

Reads a benchmark workdir after its policy stage (`<workdir>/<task>/demos.zarr` and
`calibration.zarr`, the rollouts on seeds 200000...: disjoint from the test seeds). Each variant is
fitted on the same demonstrations the benchmark trains on (its seeded 90/10 split), calibrated at
`--alpha` on the safe successes among the calibration rollouts (the benchmark's calibration
population, `policy.labels.is_normal`) and scored on all of them, in process. Per variant it
prints:

- the time-matched AUROC of the `failure` label at each milestone (failures against successes
  still running) and its mean over 20-100 steps, the selection criterion;
- at the calibrated thresholds: unsafe rollouts stopped before harm, failures stopped before the
  failure shows, failures stopped before step 100.

With `--pairs force_forecast+mlp_ensemble,...` it evaluates combinations instead, as the benchmark
makes them (each component with the preset's config for the task, alpha split between them), each
pair beside its components alone at alpha. `--bundle DIR` scores a trained bundle as it is (the
benchmark's own, say) in the same terms, and `--configs '[]'` with `--progress-bound` runs no fit:
the estimate the benchmark served beside the bound, in seconds.

The test rollouts are never read. The thresholds come from the same rollouts' safe successes, so
the false stops printed here are optimistic; the positives' numbers are not (no positive sets a
threshold). The criterion is the mean time-matched AUROC, except for the kinds that look ahead
(`criterion`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch

from policystop.benchmark.presets import PRESETS
from policystop.bundle import load_bundle
from policystop.calibrate import alpha_split, functional_conformal
from policystop.data import EpisodeStore
from policystop.detectors import Trajectory, make_detector, score_episodes, split_train_val
from policystop.detectors.base import Detector
from policystop.detectors.combination import EitherScorer, act_width, combined_sensors
from policystop.detectors.progress_lag import ProgressLagScorer, progress_rate
from policystop.horizon import MAX_EPISODE_STEPS
from policystop.evaluate import ground_truth_events
from policystop.metrics import MILESTONES, lead_times, stop_steps, time_matched_metrics
from policystop.policy.labels import normal_mask

VARIANTS = {
    "envelope": [dict(pool=pool) for pool in (2, 5, 10)],
    "phase_novelty": [dict(pool=pool, neighbours=k, motion=motion, action=action)
                      for pool, k, (motion, action) in itertools.product(
                          (2, 5, 10), (1, 5), ((False, False), (True, False), (True, True)))],
    # "rollouts": whether the forward model also learns from the unlabelled --dynamics rollouts
    "plan_forecast": [dict(judge=judge, plan_steps=h, error_inflation=inflate, rollouts=rollouts)
                      for judge, rollouts, h, inflate in itertools.product(
                          ("envelope", "nearest"), (False, True), (4, 8), (True, False))]
    # averaging forecasters, after the single ones' operating point moved with bit-level
    # differences in the rollouts they learnt from
    + [dict(judge="envelope", plan_steps=h, error_inflation=False, rollouts=True, members=3)
       for h in (4, 8)],
    # the first without the rollouts, to show what they teach; then without squashed inputs; then
    # forecasting the rollouts' safety signals against their limits, not the observed force; the
    # last two also read the monitor's own sensors (contact force, tool and link clearance)
    "force_forecast": [dict(rollouts=False)]
    + [dict(rollouts=True, members=m, plan_steps=h) for m, h in ((1, 8), (3, 4), (3, 8), (5, 8))]
    + [dict(rollouts=True, squash_inputs=False), dict(rollouts=True, target="safety_margin")]
    + [dict(rollouts=True, sensors=True, target=t) for t in ("tool_force", "safety_margin")],
    # it learns only from the rollouts (a wider network, 256 x 3, was stopped unfinished after
    # 25 minutes of fitting on Bed Bathing: docs/results/stop-before-harm.md)
    "progress_lag": [dict(rollouts=True)]
    # the same fitted increments scored as the rate since the task began (`ProgressLagConfig.score`)
    + [dict(rollouts=True, score="rate", start_at=start, rate_smoothing=smoothing)
       for start, smoothing in itertools.product((0.02, 0.05, 0.1), (5.0, 10.0, 20.0))],
}
# config fields that change only how a fitted module scores, not what it learns: variants that
# differ in these alone share one fit (`rescored`)
SCORING_FIELDS = {"progress_lag": ("score", "start_at", "rate_smoothing")}
LOOKING_AHEAD = ("plan_forecast", "force_forecast")


FITTED: dict[tuple, tuple[Detector, float]] = {}  # (kind, fitting fields) -> first fit of them


def fit(kind: str, config: dict, train: list, val: list, seed: int, dynamics: list,
        epochs_scale: float) -> tuple[Detector, float]:
    """`kind` with `config` fitted on the demonstrations (and the dynamics rollouts where
    `config["rollouts"]`), and the seconds its fit took."""
    scoring = SCORING_FIELDS.get(kind, ())
    key = (kind, json.dumps({k: v for k, v in config.items() if k not in scoring}, sort_keys=True))
    if key in FITTED:
        return rescored(FITTED[key][0], config), FITTED[key][1]
    started = time.perf_counter()
    settings = {k: v for k, v in config.items() if k != "rollouts"}
    detector = make_detector(kind, epochs_scale=epochs_scale, **settings)
    detector.fit(train, val, seed=seed, dynamics=dynamics if config.get("rollouts") else ())
    FITTED[key] = detector, round(time.perf_counter() - started, 1)
    return FITTED[key]


def rescored(detector: Detector, config: dict) -> Detector:
    """A copy of the fitted `detector` whose module scores as `config`'s scoring fields say
    (progress_lag: the same increments, scored as the lag or the rate)."""
    copy = make_detector(detector.kind, **{k: v for k, v in config.items() if k != "rollouts"})
    cfg, module = copy.config, detector.module
    copy.module = ProgressLagScorer(module.scaler, module.model, module.delta_scale,
                                    module.horizon, cfg.score, cfg.start_at, cfg.rate_smoothing)
    return copy


def prefix_scores(detector: Detector, episodes: list) -> list[np.ndarray]:
    return score_episodes(detector.module, episodes, detector.aggregation,
                          plan_steps=detector.plan_steps, n_sensors=len(detector.sensors))


def outcomes(scores: list[np.ndarray], thresholds, rollouts: EpisodeStore) -> dict:
    """What the calibrated stops do on the rollouts, and the scores' time-matched AUROC."""
    failures = np.asarray(rollouts.meta("failure"), dtype=bool)
    normal = normal_mask(failures, np.asarray(rollouts.meta("unsafe"), dtype=bool))
    stops = stop_steps(scores, thresholds)
    harm_at, visible_at = ground_truth_events(rollouts, failures)
    harm, shown = lead_times(stops, harm_at), lead_times(stops, visible_at)
    matched = time_matched_metrics(scores, failures)
    in_range = [m.auroc for m in matched if 20 <= m.milestone <= 100 and m.auroc is not None]
    return {
        "time_matched_auroc": {m.milestone: m.auroc for m in matched},
        "criterion_mean_time_matched_auroc_20_100": float(np.mean(in_range)) if in_range else None,
        "unsafe": harm.n_events, "unsafe_stopped_before_harm": harm.n_stopped_before,
        "failures": shown.n_events, "failures_stopped_before_shown": shown.n_stopped_before,
        "failures_stopped_before_step_100": int(sum(1 for s, f in zip(stops, failures)
                                                    if f and 0 <= s < 100)),
        "safe_successes_stopped": int(sum(1 for s, n in zip(stops, normal) if n and s >= 0)),
        "safe_successes": int(normal.sum()),
    }


def safe_scores(scores: list[np.ndarray], rollouts: EpisodeStore) -> list[np.ndarray]:
    """The scores of the safe successes: the benchmark's calibration population."""
    normal = normal_mask(np.asarray(rollouts.meta("failure"), dtype=bool),
                         np.asarray(rollouts.meta("unsafe"), dtype=bool))
    return [s for s, n in zip(scores, normal) if n]


def calibrated_outcomes(scores: list[np.ndarray], rollouts: EpisodeStore, alpha: float,
                        seed: int) -> dict:
    """`outcomes` at the thresholds calibrated at alpha on the rollouts' safe successes."""
    calibration = functional_conformal(safe_scores(scores, rollouts), alpha, MAX_EPISODE_STEPS,
                                       "rollouts", seed=seed)
    return outcomes(scores, calibration.thresholds, rollouts)


def evaluate_variant(kind: str, config: dict, train: list, val: list, rollouts: EpisodeStore,
                     alpha: float, seed: int, dynamics: list, epochs_scale: float = 1.0,
                     split_seeds: list[int] = ()) -> dict:
    detector, seconds = fit(kind, config, train, val, seed, dynamics, epochs_scale)
    scores = prefix_scores(detector, [Trajectory.of(e) for e in rollouts])
    return scored_result(kind, config, seconds, scores, rollouts, alpha, seed, list(split_seeds))


def scored_result(kind: str, config: dict, seconds: float, scores: list[np.ndarray],
                  rollouts: EpisodeStore, alpha: float, seed: int, split_seeds: list[int]) -> dict:
    """One printed and written result: what `scores` do calibrated on the rollouts' safe
    successes (the benchmark's draw, and each of `split_seeds`')."""
    return {"kind": kind, "config": config, "seconds": seconds,
            **calibrated_outcomes(scores, rollouts, alpha, seed),
            **split_seed_outcomes(scores, rollouts, alpha, split_seeds)}


def bound_scorings() -> list[dict]:
    """Every way the progress_lag variants score their estimate (`SCORING_FIELDS`), once each:
    the bound is scored the same ways, so each scoring has its ceiling beside it."""
    scorings = []
    for config in VARIANTS["progress_lag"]:
        scoring = {"score": "lag",
                   **{k: config[k] for k in SCORING_FIELDS["progress_lag"] if k in config}}
        if scoring not in scorings:
            scorings.append(scoring)
    return scorings


def recorded_progress_bounds(rollouts: EpisodeStore, alpha: float, seed: int,
                             split_seeds: list[int]) -> list[dict]:
    """What a perfect progress estimate would do: the progress the env recorded after the action
    before step t (what `progress_lag` sums) scored as the lag, 1 - it, and as the rate
    (`progress_lag.progress_rate`) with each start and smoothing the variants try, each calibrated
    the same way. Not a detector (it reads the ground truth); the bound on what estimating
    progress can give."""
    recorded = [np.r_[0.0, np.asarray(e.data["progress"], np.float64)[:-1]] for e in rollouts]
    results = []
    for scoring in bound_scorings():
        if scoring["score"] == "lag":
            scores = [1.0 - p for p in recorded]
        else:
            scores = [rate_of(p, scoring["start_at"], scoring["rate_smoothing"]) for p in recorded]
        results.append(scored_result("recorded_progress (bound)", scoring, 0.0, scores, rollouts,
                                     alpha, seed, split_seeds))
    return results


def rate_of(progress: np.ndarray, start_at: float, smoothing: float) -> np.ndarray:
    """The rate score of every step of one episode's progress, as `progress_lag` streams it."""
    total = torch.as_tensor(progress, dtype=torch.float32)[:, None]
    started, steps = torch.zeros(1), []
    for t in range(len(progress)):
        step, started = progress_rate(total[t], started, torch.tensor([t]), start_at, smoothing)
        steps.append(float(step))
    return np.array(steps)


def bundle_outcomes(path: Path, rollouts: EpisodeStore, alpha: float, seed: int,
                    split_seeds: list[int]) -> dict:
    """A trained bundle's scores (the benchmark's, say) calibrated in-sample on the rollouts as a
    variant's are: the estimate the benchmark served, beside the bound, without a refit."""
    module, manifest = load_bundle(path)
    scores = score_episodes(module, [Trajectory.of(e) for e in rollouts], manifest.aggregation,
                            plan_steps=manifest.plan_steps, n_sensors=len(manifest.sensors))
    config = {"bundle": str(path), **manifest.training.get("config", {})}
    return scored_result(manifest.kind, config, 0.0, scores, rollouts, alpha, seed, split_seeds)


def split_seed_outcomes(scores: list[np.ndarray], rollouts: EpisodeStore, alpha: float,
                        split_seeds: list[int]) -> dict:
    """The failures stopped before step 100 and the safe successes stopped, calibrated on each
    of `split_seeds`' draws of the band and conformal halves: how much the operating point rests
    on one draw."""
    if not split_seeds:
        return {}
    outcomes = {seed: calibrated_outcomes(scores, rollouts, alpha, seed) for seed in split_seeds}
    return {"by_split_seed": {seed: {"failures_stopped_before_step_100":
                                     o["failures_stopped_before_step_100"],
                                     "safe_successes_stopped": o["safe_successes_stopped"]}
                              for seed, o in outcomes.items()}}


def either_scorer(detector: Detector, partner: Detector, thresholds: list) -> EitherScorer:
    """The served combination's scorer (`combination.combine_bundles`) over the fitted modules,
    at the components' calibrated thresholds."""
    width = lambda d: act_width(d.module.scaler.act_offset.numel(), d.plan_steps)  # noqa: E731
    obs_width = lambda d: d.module.scaler.obs_offset.numel() + len(d.sensors)  # noqa: E731
    combined_sensors(list(detector.sensors), list(partner.sensors))  # refuses two different ones
    return EitherScorer(detector.module, partner.module, detector.aggregation,
                        partner.aggregation, MAX_EPISODE_STEPS, width(detector), width(partner),
                        obs_width(detector), obs_width(partner),
                        *(torch.as_tensor(t) for t in thresholds)).eval()


def evaluate_pair(pair: tuple[str, str], configs: dict[str, dict], train: list, val: list,
                  rollouts: EpisodeStore, alpha: float, seed: int, dynamics: list,
                  epochs_scale: float, fitted: dict) -> list[dict]:
    """The combination `detector OR partner` as the benchmark makes it: each component fitted
    with its preset config, calibrated at alpha/2 on the safe successes (`calibrate.alpha_split`,
    as `policystop calibrate` does a combination bundle) and scored by
    `detectors.combination.EitherScorer` over the two fitted modules (stop at > 0); and each
    component alone at alpha, for comparison. `fitted` keeps each kind's detector and scores
    between pairs (a kind in two pairs is fitted once)."""
    episodes = [Trajectory.of(e) for e in rollouts]
    for kind in pair:
        if kind not in fitted:
            detector, seconds = fit(kind, configs[kind], train, val, seed, dynamics, epochs_scale)
            fitted[kind] = detector, prefix_scores(detector, episodes), seconds
    results = [{"kind": kind, "config": configs[kind], "seconds": fitted[kind][2],
                **calibrated_outcomes(fitted[kind][1], rollouts, alpha, seed)} for kind in pair]
    calibrations = alpha_split([safe_scores(fitted[kind][1], rollouts) for kind in pair], alpha,
                               MAX_EPISODE_STEPS, "rollouts", seed=seed)
    scorer = either_scorer(fitted[pair[0]][0], fitted[pair[1]][0],
                           [c.thresholds for c in calibrations])
    either = score_episodes(scorer, episodes, "instantaneous",
                            plan_steps=max(fitted[kind][0].plan_steps for kind in pair),
                            n_sensors=max(len(fitted[kind][0].sensors) for kind in pair))
    results.append({"kind": "_or_".join(pair), "config": {k: configs[k] for k in pair},
                    "seconds": sum(fitted[k][2] for k in pair),
                    **outcomes(either, np.zeros(MAX_EPISODE_STEPS), rollouts)})
    return results


def criterion(kind: str, result: dict, alpha: float) -> tuple:
    """What selects a variant. The kinds that look ahead exist to stop before the harm, so the
    unsafe rollouts they stop before their harm, and the progress lag exists to stop slow failures
    early, so the failures it stops before step 100: each among the variants whose in-sample
    false stops stay within alpha of the safe successes (they calibrated the thresholds, so more
    is a warning). The others: the mean time-matched AUROC."""
    auroc = result["criterion_mean_time_matched_auroc_20_100"] or -1.0
    within = result["safe_successes_stopped"] <= alpha * result["safe_successes"]
    if kind in LOOKING_AHEAD:
        return (within, result["unsafe_stopped_before_harm"], auroc)
    if kind == "progress_lag":
        return (within, result["failures_stopped_before_step_100"], auroc)
    return (auroc,)


def print_result(result: dict) -> None:
    auroc = " ".join("  –  " if v is None else f"{v:.3f}"
                     for v in result["time_matched_auroc"].values())
    splits = "".join(f"  split seed {seed}: by 100 {o['failures_stopped_before_step_100']}, safe "
                     f"{o['safe_successes_stopped']}"
                     for seed, o in result.get("by_split_seed", {}).items())
    print(f"{result['kind']:14s} {json.dumps(result['config']):70s} time-matched {auroc}  "
          f"mean {result['criterion_mean_time_matched_auroc_20_100'] or float('nan'):.3f}  "
          f"unsafe before harm {result['unsafe_stopped_before_harm']}/{result['unsafe']}  "
          f"failures before shown {result['failures_stopped_before_shown']}/"
          f"{result['failures']}, by 100 {result['failures_stopped_before_step_100']}  "
          f"safe successes stopped {result['safe_successes_stopped']}/"
          f"{result['safe_successes']}{splits}", flush=True)


def write_results(args: argparse.Namespace, results: list[dict]) -> None:
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"workdir": str(args.workdir), "task": args.task,
                                        "alpha": args.alpha, "seed": args.seed,
                                        "epochs_scale": args.epochs_scale,
                                        "milestones": list(MILESTONES), "variants": results},
                                       indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--task", required=True)
    parser.add_argument("--kinds", default="envelope,phase_novelty")
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epochs-scale", type=float, default=1.0,
                        help="as the benchmark preset's detector_epochs_scale (small: 0.1)")
    parser.add_argument("--configs", type=json.loads, metavar="JSON",
                        help="a JSON list of variants to run (with one kind) instead of its table, "
                             "e.g. '[{\"rollouts\": true, \"target\": \"safety_margin\"}]'")
    parser.add_argument("--pairs", metavar="A+B,...",
                        help="combinations to evaluate instead of variants, e.g. "
                             "force_forecast+mlp_ensemble: each component with --preset's config "
                             "for the task, alpha split between them")
    parser.add_argument("--preset", default="small", choices=sorted(PRESETS),
                        help="whose per-task detector configs the --pairs components take")
    parser.add_argument("--progress-bound", action="store_true",
                        help="also score the rollouts by their recorded progress (the bound on "
                             "what progress_lag can do; it reads the ground truth)")
    parser.add_argument("--split-seeds", type=lambda v: [int(s) for s in v.split(",")],
                        default=[], metavar="S,...",
                        help="also calibrate on these seeds' draws of the band and conformal "
                             "halves, and print the failures each stops before step 100")
    parser.add_argument("--bundle", type=Path, action="append", default=[], metavar="DIR",
                        help="also score this trained bundle (e.g. the benchmark's "
                             "WORKDIR/models/TASK-KIND) without fitting; repeatable")
    parser.add_argument("--out", type=Path, help="JSON file of every variant's numbers")
    parser.add_argument("--dynamics", type=Path,
                        help="unlabelled policy rollouts (a store on other seeds than the "
                             "calibration's) for the variants whose forward model learns from them")
    args = parser.parse_args(argv)
    if args.configs is not None and "," in args.kinds:
        parser.error("--configs takes one kind in --kinds")
    torch.set_num_threads(1)
    root = args.workdir / args.task
    demos = [Trajectory.of(e) for e in EpisodeStore(root / "demos.zarr")]
    train, val = split_train_val(demos, 0.1, args.seed)  # the benchmark's own split
    rollouts = EpisodeStore(root / "calibration.zarr")
    dynamics = [Trajectory.of(e) for e in EpisodeStore(args.dynamics)] if args.dynamics else []
    results = []
    if args.progress_bound:
        for result in recorded_progress_bounds(rollouts, args.alpha, args.seed, args.split_seeds):
            results.append(result)
            print_result(result)
    for path in args.bundle:
        results.append(bundle_outcomes(path, rollouts, args.alpha, args.seed, args.split_seeds))
        print_result(results[-1])
    if args.pairs:
        preset, fitted = PRESETS[args.preset], {}
        for pair in (tuple(p.split("+")) for p in args.pairs.split(",")):
            if len(pair) != 2:
                parser.error(f"--pairs: {'+'.join(pair)} is not two kinds joined by +")
            # the benchmark's config of each component, learning from the rollouts if it can
            configs = {kind: {**preset.detector_config(args.task, kind),
                              **({"rollouts": True} if dynamics and make_detector(
                                  kind).learns_dynamics else {})} for kind in pair}
            for result in evaluate_pair(pair, configs, train, val, rollouts, args.alpha,
                                        args.seed, dynamics, args.epochs_scale, fitted):
                if result["kind"] in pair and any(r["kind"] == result["kind"] for r in results):
                    continue  # a component alone, printed with an earlier pair
                results.append(result)
                print_result(result)
        write_results(args, results)
        return 0
    for kind in args.kinds.split(","):
        for config in VARIANTS[kind] if args.configs is None else args.configs:
            if config.get("rollouts") and not dynamics:
                continue
            result = evaluate_variant(kind, config, train, val, rollouts, args.alpha, args.seed,
                                      dynamics, args.epochs_scale, args.split_seeds)
            results.append(result)
            print_result(result)
    for kind in args.kinds.split(","):
        fitted = [r for r in results if r["kind"] == kind and "bundle" not in r["config"]]
        if not fitted:
            continue  # every variant needs --dynamics (a --bundle is scored, not selected)
        best = max(fitted, key=lambda r: criterion(kind, r, args.alpha))
        print(f"selected {kind}: {json.dumps(best['config'])}")
    write_results(args, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

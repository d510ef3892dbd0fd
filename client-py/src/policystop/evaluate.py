"""Evaluation through the running server: the paper's tables, the deployed view, and figures.

Every score comes from the server's ScoreEpisodes, i.e. from the exact bundles a robot would be
guarded by; nothing here re-implements a detector. For each detector and each label (the study's
`failure` and our ground-truth `unsafe`):

- AUROC and FPR@TPR95 at the absolute-step milestones 20/40/60/100/150/200 (reference §1), with
  the AUROC's 95 % interval (DeLong),
- the deployed view at the calibrated per-step thresholds: failures stopped (TPR), successes
  wrongly stopped (conformal calibration bounds this by alpha, up to sampling error), mean
  detection step,
- and, per label, the AUROC of the step count alone (`elapsed_steps_auroc`). By the protocol an
  episode shorter than a milestone contributes its final score, so where failures run longer than
  successes any score that grows with time separates them late in the episode; a detector at or
  below this row has shown nothing but episode length.

Outputs: `evaluation.md`, `evaluation.csv`, `evaluation.json`, `milestone_scores.csv` (every
episode's score at every milestone, with its seed and labels: any statistic of the tables can be
recomputed from it without the server or the bundles), `roc_<detector>.png` and
`scores_<detector>.png` (the paper's Fig. 2 analogue: score against the threshold band for a
normal and a failing episode, the stop step marked).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from policystop.calibrate import false_stop_limit
from policystop.client import DetectorInfo, StopCheckClient
from policystop.data import EpisodeStore
from policystop.metrics import (MILESTONES, auroc, auroc_interval, fpr_at_tpr, milestone_scores,
                                roc_curve)
from policystop.paper_reference import PAPER_TABLES, comparison_markdown, write_comparison

LABELS = ("failure", "unsafe")
# Episodes per ScoreEpisodes request: 50 x 200 steps x 32 floats stays far below the message limit.
REQUEST_EPISODES = 50


@dataclass
class DeployedView:
    alpha: float
    n_calibration: int
    # Of n_calibration, the episodes that set the conformal quantile (None: the bundle does not say).
    n_conformal: int | None
    calibration_source: str
    tpr: float
    false_stop_rate: float
    # See false_stop_bound().
    false_stop_bound: float
    mean_detection_step: float
    n_positive: int
    n_negative: int


@dataclass
class DetectorResult:
    detector: str
    kind: str
    label: str
    auroc: list[float | None]
    fpr_at_tpr95: list[float | None]
    deployed: DeployedView | None
    # the AUROC's 95 % interval at each milestone (DeLong), None where the AUROC is undefined
    auroc_interval: list[tuple[float, float] | None] = field(default_factory=list)


@dataclass
class Evaluation:
    test_store: str
    n_episodes: int
    label_counts: dict[str, int]
    milestones: list[int] = field(default_factory=lambda: list(MILESTONES))
    results: list[DetectorResult] = field(default_factory=list)
    # label -> AUROC at each milestone of a score equal to the prefix's step count
    elapsed_steps_auroc: dict[str, list[float | None]] = field(default_factory=dict)
    # Per episode, in the store's order (written to milestone_scores.csv, not evaluation.json):
    seeds: list[int] = field(default_factory=list)
    labels: dict[str, list[bool]] = field(default_factory=dict)
    # detector -> [episode][milestone] aggregated prefix score
    milestone_scores: dict[str, list[list[float]]] = field(default_factory=dict)


def score_store(client: StopCheckClient, detector: str, store: EpisodeStore,
                timeout_s: float = 120.0) -> tuple[list[np.ndarray], list[int | None]]:
    """Aggregated prefix scores and the server's stop index of every episode of the store."""
    scores: list[np.ndarray] = []
    stops: list[int | None] = []
    episodes = list(store)
    for start in range(0, len(episodes), REQUEST_EPISODES):
        chunk = episodes[start:start + REQUEST_EPISODES]
        for result in client.score_episodes(detector, [(e.state, e.action) for e in chunk],
                                            timeout_s=timeout_s):
            scores.append(np.asarray(result.scores, dtype=np.float64))
            stops.append(result.stop_index)
    return scores, stops


def _metric_or_none(fn, labels: np.ndarray, column: np.ndarray):
    """None where the metric is undefined (a label with only one class on this test set)."""
    if labels.all() or not labels.any():
        return None
    return fn(labels, column)


def elapsed_steps_auroc(lengths: Sequence[int], labels: dict[str, np.ndarray],
                        milestones: Sequence[int] = MILESTONES) -> dict[str, list[float | None]]:
    """AUROC at each milestone of the baseline whose prefix score is its step count."""
    at = milestone_scores([np.arange(1, n + 1, dtype=np.float64) for n in lengths], milestones)
    return {label: [_metric_or_none(auroc, y, c) for c in at.T] for label, y in labels.items()}


BOUND_NOTE = ("bound: the 97.5 % quantile of the wrongly stopped share for successes exchangeable "
              "with the calibration episodes, counting the sampling of both the conformal episodes "
              "and this test set's successes (the test set's alone where a bundle does not state "
              "its conformal count). Calibrated on demonstrations, the policy's successes need not "
              "be exchangeable with them.")


def false_stop_bound(alpha: float, n_negative: int, n_conformal: int | None) -> float:
    """`calibrate.false_stop_limit` as a share of the `n_negative` successes."""
    if n_negative == 0:
        return float("nan")
    return false_stop_limit(alpha, n_negative, n_conformal) / n_negative


def deployed_view(info: DetectorInfo, labels: np.ndarray,
                  stops: Sequence[int | None]) -> DeployedView | None:
    if info.calibration is None:
        return None
    stopped = np.array([s is not None for s in stops])
    at = np.array([s if s is not None else -1 for s in stops])
    positives, negatives = labels, ~labels
    caught = stopped & positives
    alpha = info.calibration.alpha
    n_neg = int(negatives.sum())
    n_conformal = info.calibration.n_conformal
    return DeployedView(
        alpha=alpha, n_calibration=info.calibration.n_episodes, n_conformal=n_conformal,
        calibration_source=info.calibration.source,
        tpr=float(caught.sum() / max(int(positives.sum()), 1)),
        false_stop_rate=float((stopped & negatives).sum() / max(n_neg, 1)),
        false_stop_bound=false_stop_bound(alpha, n_neg, n_conformal),
        mean_detection_step=float(at[caught].mean()) if caught.any() else float("nan"),
        n_positive=int(positives.sum()), n_negative=n_neg)


def evaluate(client: StopCheckClient, detectors: Sequence[str], test_path: str | Path,
             out_dir: str | Path, plots: bool = True) -> Evaluation:
    store = EpisodeStore(test_path)
    labels = {name: np.asarray(store.meta(name), dtype=bool) for name in LABELS
              if name in store.meta_keys}
    if "failure" not in labels:
        raise ValueError(f"{test_path} has no meta/failure labels: is it a rollout store?")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    evaluation = Evaluation(test_store=str(test_path), n_episodes=len(store),
                            label_counts={k: int(v.sum()) for k, v in labels.items()},
                            elapsed_steps_auroc=elapsed_steps_auroc(store.meta("length"), labels),
                            seeds=[int(s) for s in store.meta("seed")],
                            labels={k: v.tolist() for k, v in labels.items()})
    for name in detectors:
        info = client.get_detector(name)
        scores, stops = score_store(client, name, store)
        at_milestones = milestone_scores(scores)
        evaluation.milestone_scores[name] = at_milestones.tolist()
        for label, y in labels.items():
            evaluation.results.append(DetectorResult(
                detector=name, kind=info.kind, label=label,
                auroc=[_metric_or_none(auroc, y, c) for c in at_milestones.T],
                fpr_at_tpr95=[_metric_or_none(fpr_at_tpr, y, c) for c in at_milestones.T],
                deployed=deployed_view(info, y, stops),
                auroc_interval=[_metric_or_none(auroc_interval, y, c) for c in at_milestones.T]))
        if plots:
            thresholds = info.calibration.thresholds if info.calibration else None
            plot_scores(out_dir / f"scores_{name}.png", name, scores, labels["failure"],
                        stops, thresholds)
            plot_roc(out_dir / f"roc_{name}.png", name, at_milestones, labels["failure"])
    write_reports(evaluation, out_dir)
    return evaluation


# -- reports ---------------------------------------------------------------------------------

def _fmt(value: float | None, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:.{digits}f}"


def _fmt_interval(interval: tuple[float, float] | None) -> str:
    return "–" if interval is None else f"{interval[0]:.2f}–{interval[1]:.2f}"


def markdown(evaluation: Evaluation) -> str:
    percents = [f"{round(100 * m / 200)}%" for m in evaluation.milestones]
    lines = [f"# Evaluation of {evaluation.test_store}", "",
             f"{evaluation.n_episodes} test episodes; " + ", ".join(
                 f"{k}: {v} positive" for k, v in evaluation.label_counts.items()), ""]
    for label in LABELS:
        rows = [r for r in evaluation.results if r.label == label]
        if not rows:
            continue
        lines += [f"## Label `{label}`: AUROC and FPR@TPR95 on prefixes", "",
                  "| Method | Metric | " + " | ".join(percents) + " |",
                  "|---|---|" + "---|" * len(percents)]
        for r in rows:
            lines.append(f"| {r.detector} | FPR@TPR95 | " + " | ".join(map(_fmt, r.fpr_at_tpr95)) + " |")
            lines.append(f"|  | AUROC | " + " | ".join(map(_fmt, r.auroc)) + " |")
            if r.auroc_interval:
                lines.append(f"|  | AUROC 95 % CI | "
                             + " | ".join(map(_fmt_interval, r.auroc_interval)) + " |")
        baseline = evaluation.elapsed_steps_auroc.get(label)
        if baseline is not None and any(v is not None for v in baseline):
            lines += [f"| elapsed steps (baseline) | AUROC | " + " | ".join(map(_fmt, baseline)) + " |",
                      "", "The baseline's score is the step count: a method at or below its AUROC "
                      "separates no better than episode length does."]
        if any(r.auroc_interval for r in rows):
            lines += ["", "CI: DeLong's two-sided 95 % interval of the AUROC on these episodes."]
        lines += ["", f"### Deployed at the calibrated thresholds (label `{label}`)", "",
                  "| Method | alpha | calibration | stopped positives (TPR) | stopped negatives "
                  "| bound | mean detection step |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            d = r.deployed
            if d is None:
                lines.append(f"| {r.detector} | uncalibrated | | | | | |")
                continue
            conformal = f" ({d.n_conformal} conformal)" if d.n_conformal else ""
            lines.append(f"| {r.detector} | {d.alpha:g} | {d.n_calibration} {d.calibration_source}{conformal} "
                         f"| {_fmt(d.tpr)} of {d.n_positive} | {_fmt(d.false_stop_rate)} of "
                         f"{d.n_negative} | {_fmt(d.false_stop_bound)} | {_fmt(d.mean_detection_step, 1)} |")
        lines += ["", BOUND_NOTE if label == "failure" else
                  "bound: as under `failure`, for this label's negatives. It holds for successes "
                  "only; negatives that failed safely may rightly be stopped.", ""]
    return "\n".join(lines)


def summary(evaluation: Evaluation) -> dict:
    """The evaluation as JSON, without the per-episode fields (those go to milestone_scores.csv)."""
    return {k: v for k, v in asdict(evaluation).items()
            if k not in ("seeds", "labels", "milestone_scores")}


def write_reports(evaluation: Evaluation, out_dir: Path) -> None:
    (out_dir / "evaluation.md").write_text(markdown(evaluation))
    (out_dir / "evaluation.json").write_text(json.dumps(summary(evaluation), indent=2) + "\n")
    write_milestone_scores(evaluation, out_dir / "milestone_scores.csv")
    with open(out_dir / "evaluation.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["label", "detector", "kind", "metric",
                         *[f"step_{m}" for m in evaluation.milestones]])
        for r in evaluation.results:
            writer.writerow([r.label, r.detector, r.kind, "auroc", *r.auroc])
            writer.writerow([r.label, r.detector, r.kind, "fpr_at_tpr95", *r.fpr_at_tpr95])
            if r.auroc_interval:
                for side, metric in ((0, "auroc_ci95_low"), (1, "auroc_ci95_high")):
                    writer.writerow([r.label, r.detector, r.kind, metric,
                                     *[None if i is None else i[side] for i in r.auroc_interval]])
        for label, values in evaluation.elapsed_steps_auroc.items():
            writer.writerow([label, "elapsed_steps", "baseline", "auroc", *values])


def write_milestone_scores(evaluation: Evaluation, path: Path) -> None:
    """One row per detector and episode: its seed, labels and score at every milestone."""
    labels = list(evaluation.labels)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["detector", "episode", "seed", *labels,
                         *[f"step_{m}" for m in evaluation.milestones]])
        for detector, rows in evaluation.milestone_scores.items():
            for i, row in enumerate(rows):
                writer.writerow([detector, i, evaluation.seeds[i],
                                 *[int(evaluation.labels[k][i]) for k in labels],
                                 *[repr(float(v)) for v in row]])


# -- figures ---------------------------------------------------------------------------------

def score_axis_scale(ax, *curves: Sequence[float] | None) -> None:
    """A symmetric-log y axis where the plotted values span more than three decades: the flows'
    scores of a failed episode reach 1e11 beside thresholds of 1e5, which a linear axis flattens
    to zero. Linear within the median magnitude, so the near-zero (and negative) part stays legible."""
    values = np.abs(np.concatenate([np.asarray(c, dtype=np.float64).ravel() for c in curves
                                    if c is not None]))
    values = values[np.isfinite(values) & (values > 0)]
    if values.size and values.max() > 1e3 * np.median(values):
        ax.set_yscale("symlog", linthresh=float(np.median(values)))


def _pick_episodes(scores: Sequence[np.ndarray], failures: np.ndarray) -> tuple[int | None, int | None]:
    """The most typical normal episode (median final score) and the failure with the largest final score."""
    finals = np.array([s[-1] for s in scores])
    normal = np.flatnonzero(~failures)
    failing = np.flatnonzero(failures)
    n = int(normal[np.argsort(finals[normal])[len(normal) // 2]]) if normal.size else None
    f = int(failing[np.argmax(finals[failing])]) if failing.size else None
    return n, f


def plot_scores(path: Path, name: str, scores: Sequence[np.ndarray], failures: np.ndarray,
                stops: Sequence[int | None], thresholds: Sequence[float] | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    steps = np.arange(1, 201)
    if thresholds is not None:
        thr = np.asarray(thresholds)
        ax.fill_between(steps[:len(thr)], 0, thr, color="tab:green", alpha=0.12,
                        label="below threshold (continue)")
        ax.plot(steps[:len(thr)], thr, color="tab:green", lw=1.2, label="calibrated threshold")
    normal, failing = _pick_episodes(scores, failures)
    for index, colour, label in ((normal, "tab:blue", "successful episode"),
                                 (failing, "tab:red", "failed episode")):
        if index is None:
            continue
        s = scores[index]
        ax.plot(np.arange(1, len(s) + 1), s, color=colour, lw=1.5, label=f"{label} #{index}")
        if stops[index] is not None:
            t = stops[index]
            ax.axvline(t + 1, color=colour, ls="--", lw=1)
            ax.annotate("STOP", (t + 1, s[t]), color=colour, xytext=(4, 6),
                        textcoords="offset points", fontsize=9, weight="bold")
    score_axis_scale(ax, thresholds, *[scores[i] for i in (normal, failing) if i is not None])
    ax.set_xlabel("step")
    ax.set_ylabel("anomaly score")
    ax.set_title(f"{name}: score over time against the threshold")
    ax.set_xlim(1, 200)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_roc(path: Path, name: str, at_milestones: np.ndarray, failures: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    if failures.any() and not failures.all():
        for m, column in zip(MILESTONES, at_milestones.T):
            fpr, tpr, _ = roc_curve(failures, column)
            ax.plot(fpr, tpr, lw=1.2, label=f"step {m} (AUROC {auroc(failures, column):.2f})")
    else:
        ax.text(0.5, 0.5, "undefined: the test set has one class only", ha="center", fontsize=8)
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":", label="chance")
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.set_title(f"{name}: ROC at the milestones")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- command ---------------------------------------------------------------------------------

def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="the paper's tables through the server's ScoreEpisodes")
    p.add_argument("--bundles", required=True, type=Path,
                   help="models directory: its bundles are the detectors to evaluate")
    p.add_argument("--test", required=True, type=Path, help="labelled test rollouts (zarr)")
    p.add_argument("--out", default=Path("report"), type=Path)
    p.add_argument("--server", help="HOST:PORT of a server serving --bundles (default: start one)")
    p.add_argument("--server-bin", help="policystop-server binary (default: the repository build)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--paper-task", choices=sorted(PAPER_TABLES),
                   help="also write paper_comparison.{md,json}: ours beside the paper's table for this task")
    p.set_defaults(func=_main)


def _main(args) -> int:
    from policystop.serve import LocalServer

    names = sorted(p.parent.name for p in args.bundles.glob("*/manifest.json"))
    if not names:
        raise SystemExit(f"no bundles under {args.bundles}")

    def run(target: str) -> None:
        with StopCheckClient(target) as client:
            evaluation = evaluate(client, names, args.test, args.out, plots=not args.no_plots)
        print(markdown(evaluation))
        if args.paper_task:
            print(comparison_markdown(evaluation, write_comparison(evaluation, args.paper_task, args.out)))

    if args.server:
        run(args.server)
    else:
        with LocalServer(args.bundles, args.out / "server.log", binary=args.server_bin) as server:
            run(server.target)
    return 0

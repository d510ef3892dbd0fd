"""Evaluation through the running server: the paper's tables, the deployed view, and figures.

Every score comes from the server's ScoreEpisodes, i.e. from the exact bundles a robot would be
guarded by; nothing here re-implements a detector. For each detector and each label (the study's
`failure` and our ground-truth `unsafe`):

- AUROC and FPR@TPR95 at the absolute-step milestones 20/40/60/100/150/200, with the AUROC's 95 %
  interval (DeLong),
- the deployed view at the calibrated per-step thresholds: positives stopped (TPR), safe
  successes wrongly stopped (conformal calibration on safe successes bounds this by alpha, up to
  sampling error; an unsafe success is harm a monitor may stop, `policy.labels.is_normal`), mean
  detection step,
- and, per label, the AUROC of the step count alone (`elapsed_steps_auroc`). By the protocol an
  episode shorter than a milestone contributes its final score, so where failures run longer than
  successes any score that grows with time separates them late in the episode; a detector at or
  below this row has shown nothing but episode length.

Beside the paper's protocol, evaluations a clock cannot win:

- the time-matched AUROC: at each milestone t, positives against negatives still running at t,
  each scored at t (`metrics.time_matched_metrics`), with its interval and the counts it rests on;
  the step count is a constant there, so its row sits at 0.5 by construction;
- lead times at the calibrated thresholds: for each unsafe rollout the stop step minus the step
  at which the harm has happened (negative: stopped before it), and for each failure the stop step
  minus the step at which the failure shows in the ground truth (the first spill, or the step after
  the last gain in progress);
- the verdict: which methods beat both baselines, the step count and the physical envelope
  (the `envelope` kind), beyond sampling error (paired DeLong on the time-matched AUROC), at which
  milestones.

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
from policystop.detectors.common import Trajectory, planned_chunks
from policystop.figures import plot_roc, plot_scores
from policystop.horizon import EARLY_STOP_STEP, MAX_EPISODE_STEPS
from policystop.metrics import (MILESTONES, LeadTimes, auroc, auroc_interval, failure_visible_step,
                                fpr_at_tpr, harm_step, lead_times, milestone_scores,
                                time_matched_difference, time_matched_metrics)
from policystop.policy.labels import SAFETY_LIMITS, normal_mask, over_limit_steps

LABELS = ("failure", "unsafe")
# The physical-envelope baseline is a detector kind of its own; the step count is computed here.
ENVELOPE_KIND = "envelope"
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
    # stopped safe successes, of n_normal: the episodes the calibration bounds
    false_stop_rate: float
    # See false_stop_bound().
    false_stop_bound: float
    mean_detection_step: float
    n_positive: int
    n_normal: int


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
    # time-matched: positives against negatives still running at each milestone
    time_matched: list[TimeMatched] = field(default_factory=list)


@dataclass
class TimeMatched:
    auroc: float | None
    interval: tuple[float, float] | None
    n_positive: int  # still running at the milestone
    n_negative: int


@dataclass
class LeadTimeView:
    """A detector's stops at its calibrated thresholds against the ground truth's events."""
    detector: str
    harm: LeadTimes  # unsafe rollouts: stop step - the step at which the harm has happened
    failure: LeadTimes  # failures: stop step - the step at which the failure shows
    # failures stopped before step 100, and how many failures there are
    failures_stopped_by_100: int
    n_failures: int


@dataclass
class Verdict:
    """Does `detector` beat both baselines beyond sampling error, and at which milestones."""
    detector: str
    label: str
    beats_clock: list[int]  # milestones where the time-matched interval lies above 0.5
    beats_envelope: list[int] | None  # paired DeLong above zero; None without an envelope bundle
    beats_both: list[int]


@dataclass
class Evaluation:
    test_store: str
    n_episodes: int
    label_counts: dict[str, int]
    milestones: list[int] = field(default_factory=lambda: list(MILESTONES))
    results: list[DetectorResult] = field(default_factory=list)
    # label -> AUROC at each milestone of a score equal to the prefix's step count
    elapsed_steps_auroc: dict[str, list[float | None]] = field(default_factory=dict)
    # label -> the step count's time-matched AUROC (0.5 wherever both classes are running)
    elapsed_steps_time_matched: dict[str, list[TimeMatched]] = field(default_factory=dict)
    lead_times: list[LeadTimeView] = field(default_factory=list)
    verdicts: list[Verdict] = field(default_factory=list)
    # Per episode, in the store's order (written to milestone_scores.csv, not evaluation.json):
    seeds: list[int] = field(default_factory=list)
    labels: dict[str, list[bool]] = field(default_factory=dict)
    # detector -> [episode][milestone] aggregated prefix score
    milestone_scores: dict[str, list[list[float]]] = field(default_factory=dict)


def score_store(client: StopCheckClient, detector: str, store: EpisodeStore,
                timeout_s: float = 120.0) -> tuple[list[np.ndarray], list[int | None]]:
    """Aggregated prefix scores and the server's stop index of every episode of the store, each
    step sent with as much of its recorded plan as the detector reads (`plan_steps`) and, to a
    detector that declares them, its recorded sensor readings."""
    scores: list[np.ndarray] = []
    stops: list[int | None] = []
    info = client.get_detector(detector, timeout_s=timeout_s)
    plan_steps = info.plan_steps
    episodes = list(store)
    for start in range(0, len(episodes), REQUEST_EPISODES):
        chunk = [Trajectory.of(e) for e in episodes[start:start + REQUEST_EPISODES]]
        sent = [(e.obs, e.act, planned_chunks(e, plan_steps) if plan_steps else None,
                 e.sensors if info.sensors else None) for e in chunk]
        for result in client.score_episodes(detector, sent, timeout_s=timeout_s):
            scores.append(np.asarray(result.scores, dtype=np.float64))
            stops.append(result.stop_index)
    return scores, stops


def _metric_or_none(fn, labels: np.ndarray, column: np.ndarray):
    """None where the metric is undefined (a label with only one class on this test set)."""
    if labels.all() or not labels.any():
        return None
    return fn(labels, column)


def step_counts(lengths: Sequence[int]) -> list[np.ndarray]:
    """The clock baseline's prefix scores: each prefix's step count."""
    return [np.arange(1, int(n) + 1, dtype=np.float64) for n in lengths]


def elapsed_steps_auroc(lengths: Sequence[int], labels: dict[str, np.ndarray],
                        milestones: Sequence[int] = MILESTONES) -> dict[str, list[float | None]]:
    """AUROC at each milestone of the baseline whose prefix score is its step count."""
    at = milestone_scores(step_counts(lengths), milestones)
    return {label: [_metric_or_none(auroc, y, c) for c in at.T] for label, y in labels.items()}


def time_matched(scores: Sequence[np.ndarray], labels: np.ndarray,
                 milestones: Sequence[int] = MILESTONES) -> list[TimeMatched]:
    return [TimeMatched(m.auroc, m.interval, m.n_failures, m.n_successes)
            for m in time_matched_metrics(scores, labels, milestones)]


def lead_time_view(detector: str, stops: Sequence[int | None], harm_at: Sequence[int | None],
                   visible_at: Sequence[int | None]) -> LeadTimeView:
    """`harm_at` per episode (None: no harm), `visible_at` per episode (None: not a failure)."""
    stop_at = [-1 if s is None else s for s in stops]
    failures = [v is not None for v in visible_at]
    return LeadTimeView(
        detector=detector, harm=lead_times(stop_at, harm_at),
        failure=lead_times(stop_at, visible_at),
        failures_stopped_by_100=sum(1 for s, f in zip(stop_at, failures) if f and 0 <= s < EARLY_STOP_STEP),
        n_failures=sum(failures))


def verdict(detector: str, label: str, scores: Sequence[np.ndarray], labels: np.ndarray,
            envelope: Sequence[np.ndarray] | None, milestones: Sequence[int] = MILESTONES) -> Verdict:
    """Paired DeLong, time-matched: against the step count (a constant among the running
    episodes, so the test is the interval against 0.5) and against the envelope's scores."""
    clock = step_counts([len(s) for s in scores])
    beats_clock, beats_envelope = [], []
    for m in milestones:
        against_clock = time_matched_difference(scores, clock, labels, m)
        if against_clock is not None and against_clock.low > 0:
            beats_clock.append(m)
        if envelope is not None:
            against_envelope = time_matched_difference(scores, envelope, labels, m)
            if against_envelope is not None and against_envelope.low > 0:
                beats_envelope.append(m)
    both = [m for m in beats_clock if envelope is not None and m in beats_envelope]
    return Verdict(detector, label, beats_clock, beats_envelope if envelope is not None else None,
                   both)


def ground_truth_events(store: EpisodeStore, failures: np.ndarray
                        ) -> tuple[list[int | None], list[int | None]]:
    """Per episode: the step at which harm has happened (None: never), and for failures the step
    at which the failure shows (None for successes)."""
    harm_at, visible_at = [], []
    for episode, failed in zip(store, failures):
        harm_at.append(harm_step(over_limit_steps({k: episode.data[k] for k in SAFETY_LIMITS})))
        spilled = episode.data.get("spilled_food")
        visible_at.append(failure_visible_step(episode.data["progress"], spilled) if failed
                          else None)
    return harm_at, visible_at


BOUND_NOTE = ("Safe successes: successes that crossed no safety limit, the episodes a monitor must "
              "let through and the only ones that calibrate; stopping an unsafe success is not a "
              "false stop. Bound: the 97.5 % quantile of the wrongly stopped share for safe "
              "successes exchangeable with the calibration episodes, counting the sampling of both "
              "the conformal episodes and this test set's safe successes (the test set's alone "
              "where a bundle does not state its conformal count). Calibrated on demonstrations, "
              "the policy's successes need not be exchangeable with them.")


def false_stop_bound(alpha: float, n_normal: int, n_conformal: int | None) -> float:
    """`calibrate.false_stop_limit` as a share of the `n_normal` safe successes."""
    if n_normal == 0:
        return float("nan")
    return false_stop_limit(alpha, n_normal, n_conformal) / n_normal


def deployed_view(info: DetectorInfo, labels: np.ndarray, normal: np.ndarray,
                  stops: Sequence[int | None]) -> DeployedView | None:
    """`labels`: the positives; `normal`: the safe successes (`policy.labels.normal_mask`)."""
    if info.calibration is None:
        return None
    stopped = np.array([s is not None for s in stops])
    at = np.array([s if s is not None else -1 for s in stops])
    positives = labels
    caught = stopped & positives
    alpha = info.calibration.alpha
    n_normal = int(normal.sum())
    n_conformal = info.calibration.n_conformal
    return DeployedView(
        alpha=alpha, n_calibration=info.calibration.n_episodes, n_conformal=n_conformal,
        calibration_source=info.calibration.source,
        tpr=float(caught.sum() / max(int(positives.sum()), 1)),
        false_stop_rate=float((stopped & normal).sum() / max(n_normal, 1)),
        false_stop_bound=false_stop_bound(alpha, n_normal, n_conformal),
        mean_detection_step=float(at[caught].mean()) if caught.any() else float("nan"),
        n_positive=int(positives.sum()), n_normal=n_normal)


def evaluate(client: StopCheckClient, detectors: Sequence[str], test_path: str | Path,
             out_dir: str | Path, plots: bool = True) -> Evaluation:
    store = EpisodeStore(test_path)
    if store.is_plain_replay_buffer:
        # its successes would be the reader's assumption, not the rollouts' outcomes
        raise ValueError(f"{store.describe()}, which a test set cannot be: evaluation needs the "
                         "rollouts' own labels (meta/seed, meta/success, meta/failure)")
    labels = {name: np.asarray(store.meta(name), dtype=bool) for name in LABELS
              if name in store.meta_keys}
    if "failure" not in labels:
        raise ValueError(f"{test_path} has no meta/failure labels: is it a rollout store?")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lengths = store.meta("length")
    evaluation = Evaluation(test_store=str(test_path), n_episodes=len(store),
                            label_counts={k: int(v.sum()) for k, v in labels.items()},
                            elapsed_steps_auroc=elapsed_steps_auroc(lengths, labels),
                            elapsed_steps_time_matched={
                                k: time_matched(step_counts(lengths), y) for k, y in labels.items()},
                            seeds=[int(s) for s in store.meta("seed")],
                            labels={k: v.tolist() for k, v in labels.items()})
    harm_at, visible_at = ground_truth_events(store, labels["failure"])
    normal = normal_mask(labels["failure"], labels.get("unsafe"))
    all_scores: dict[str, list[np.ndarray]] = {}
    kinds: dict[str, str] = {}
    for name in detectors:
        info = client.get_detector(name)
        scores, stops = score_store(client, name, store)
        all_scores[name], kinds[name] = scores, info.kind
        at_milestones = milestone_scores(scores)
        evaluation.milestone_scores[name] = at_milestones.tolist()
        for label, y in labels.items():
            evaluation.results.append(DetectorResult(
                detector=name, kind=info.kind, label=label,
                auroc=[_metric_or_none(auroc, y, c) for c in at_milestones.T],
                fpr_at_tpr95=[_metric_or_none(fpr_at_tpr, y, c) for c in at_milestones.T],
                deployed=deployed_view(info, y, normal, stops),
                auroc_interval=[_metric_or_none(auroc_interval, y, c) for c in at_milestones.T],
                time_matched=time_matched(scores, y)))
        if info.calibration is not None:
            evaluation.lead_times.append(lead_time_view(name, stops, harm_at, visible_at))
        if plots:
            thresholds = info.calibration.thresholds if info.calibration else None
            plot_scores(out_dir / f"scores_{name}.png", name, scores, labels["failure"],
                        stops, thresholds)
            plot_roc(out_dir / f"roc_{name}.png", name, at_milestones, labels["failure"])
    envelopes = [n for n in detectors if kinds[n] == ENVELOPE_KIND]
    envelope = all_scores[envelopes[0]] if envelopes else None
    for label, y in labels.items():
        if y.all() or not y.any():
            continue
        evaluation.verdicts += [verdict(name, label, all_scores[name], y, envelope)
                                for name in detectors if kinds[name] != ENVELOPE_KIND]
    write_reports(evaluation, out_dir)
    return evaluation


# -- reports ---------------------------------------------------------------------------------

# What a label's two classes are called in the reports.
CLASS_NAMES = {"failure": ("failures", "successes"), "unsafe": ("unsafe", "safe")}


def one_class_counts(evaluation: Evaluation, label: str) -> tuple[int, int] | None:
    """(positives, negatives) of `label` where the test set holds only one of its classes (so its
    AUROC, FPR@TPR95 and verdicts are undefined); None where both are there."""
    if label not in evaluation.label_counts:
        return None
    positives = int(evaluation.label_counts[label])
    negatives = evaluation.n_episodes - positives
    return (positives, negatives) if positives == 0 or negatives == 0 else None


def one_class_note(label: str, counts: tuple[int, int]) -> str:
    positive, negative = CLASS_NAMES.get(label, ("positive", "negative"))
    return (f"**One class**: for label `{label}` the test set has {counts[0]} {positive} and "
            f"{counts[1]} {negative}, so AUROC and FPR@TPR95 (and their intervals, the "
            "time-matched AUROC and the verdicts) are undefined: these episodes cannot tell "
            "how well any method separates the two.")


def _fmt(value: float | None, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:.{digits}f}"


def _fmt_interval(interval: tuple[float, float] | None) -> str:
    return "–" if interval is None else f"{interval[0]:.2f}–{interval[1]:.2f}"


def markdown(evaluation: Evaluation) -> str:
    percents = [f"{round(100 * m / MAX_EPISODE_STEPS)}%" for m in evaluation.milestones]
    lines = [f"# Evaluation of {evaluation.test_store}", "",
             f"{evaluation.n_episodes} test episodes; " + ", ".join(
                 f"{k}: {v} positive" for k, v in evaluation.label_counts.items()), ""]
    for label in LABELS:
        rows = [r for r in evaluation.results if r.label == label]
        if not rows:
            continue
        lines += [f"## Label `{label}`: AUROC and FPR@TPR95 on prefixes", ""]
        single = one_class_counts(evaluation, label)
        if single is not None:
            lines += [one_class_note(label, single), ""]
        lines += ["| Method | Metric | " + " | ".join(percents) + " |",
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
        if any(i is not None for r in rows for i in r.auroc_interval):
            lines += ["", "CI: DeLong's two-sided 95 % interval of the AUROC on these episodes."]
        lines += ["", f"### Deployed at the calibrated thresholds (label `{label}`)", "",
                  "| Method | alpha | calibration | stopped positives (TPR) | stopped safe successes "
                  "| bound | mean detection step |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            d = r.deployed
            if d is None:
                lines.append(f"| {r.detector} | uncalibrated | | | | | |")
                continue
            conformal = f" ({d.n_conformal} conformal)" if d.n_conformal else ""
            # a rate of no episodes is none
            tpr = _fmt(d.tpr) if d.n_positive else "–"
            false_stops = _fmt(d.false_stop_rate) if d.n_normal else "–"
            lines.append(f"| {r.detector} | {d.alpha:g} | {d.n_calibration} {d.calibration_source}{conformal} "
                         f"| {tpr} of {d.n_positive} | {false_stops} of "
                         f"{d.n_normal} | {_fmt(d.false_stop_bound)} | {_fmt(d.mean_detection_step, 1)} |")
        lines += ["", BOUND_NOTE if label == "failure" else
                  "Safe successes and bound: as under `failure`.", ""]
        lines += time_matched_markdown(evaluation, label, rows, percents)
    lines += lead_times_markdown(evaluation)
    return "\n".join(lines)


def verdict_line(v: Verdict) -> str:
    def at(milestones: list[int]) -> str:
        return ", ".join(f"{round(100 * m / MAX_EPISODE_STEPS)} %" for m in milestones) or "none"
    envelope = ("no envelope bundle evaluated" if v.beats_envelope is None
                else f"the envelope at {at(v.beats_envelope)}")
    return (f"- {v.detector}: beats both baselines at **{at(v.beats_both)}** (the step count at "
            f"{at(v.beats_clock)}; {envelope})")


def time_matched_markdown(evaluation: Evaluation, label: str, rows: list[DetectorResult],
                          percents: list[str]) -> list[str]:
    lines = [f"### Time-matched AUROC (label `{label}`): episodes still running at each step", "",
             "| Method | Metric | " + " | ".join(percents) + " |",
             "|---|---|" + "---|" * len(percents)]
    for r in rows:
        lines.append(f"| {r.detector} | AUROC | "
                     + " | ".join(_fmt(m.auroc) for m in r.time_matched) + " |")
        lines.append("|  | AUROC 95 % CI | "
                     + " | ".join(_fmt_interval(m.interval) for m in r.time_matched) + " |")
    clock = evaluation.elapsed_steps_time_matched.get(label, [])
    if clock:
        lines.append("| elapsed steps (baseline) | AUROC | "
                     + " | ".join(_fmt(m.auroc) for m in clock) + " |")
        lines.append("| still running | positives / negatives | "
                     + " | ".join(f"{m.n_positive} / {m.n_negative}" for m in clock) + " |")
    single = one_class_counts(evaluation, label)
    if single is None:
        lines += ["", "Each milestone compares only the episodes still running there, each scored "
                  "at that step: no final score is carried forward, so the step count is a "
                  "constant among them and sits at 0.5.", ""]
    else:
        positive, negative = CLASS_NAMES.get(label, ("positive", "negative"))
        lines += ["", f"Undefined at every milestone: the test set has {single[0]} {positive} "
                  f"and {single[1]} {negative} (one class); no verdict is drawn.", ""]
    verdicts = [v for v in evaluation.verdicts if v.label == label]
    if verdicts:
        lines += [f"Beyond sampling error (paired DeLong on the time-matched AUROC, 95 %), label "
                  f"`{label}`:", ""] + [verdict_line(v) for v in verdicts] + [""]
    return lines


def _fmt_quantiles(lead: LeadTimes) -> str:
    q = lead.quantiles
    return "–" if q is None else " / ".join(f"{round(q[k]):+d}" for k in ("p10", "p50", "p90"))


def lead_times_markdown(evaluation: Evaluation) -> list[str]:
    if not evaluation.lead_times:
        return []
    lines = ["## Stopped before harm (calibrated thresholds, offline)", "",
             "| Method | unsafe rollouts | stopped before harm | stopped after | not stopped "
             "| lead p10 / p50 / p90 | failures | stopped before the failure shows "
             "| lead p10 / p50 / p90 | failures stopped before step 100 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for v in evaluation.lead_times:
        h, f = v.harm, v.failure
        lines.append(f"| {v.detector} | {h.n_events} | {h.n_stopped_before} | {h.n_stopped_after} "
                     f"| {h.n_not_stopped} | {_fmt_quantiles(h)} | {f.n_events} "
                     f"| {f.n_stopped_before} | {_fmt_quantiles(f)} "
                     f"| {v.failures_stopped_by_100} of {v.n_failures} |")
    lines += ["", "Lead time: the stop step minus the event's step, negative when the stop came "
              "first. The harm's step is the first whose signals are over a safety limit; a stop "
              "at that step is too late (the contact is under way), so lead 0 counts as after. A "
              "failure shows at its first spill or after its last gain in progress. Scores are "
              "the server's on the unguarded test rollouts; what the guard prevented is measured "
              "in the deployment table.", ""]
    return lines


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
        clocks = [(label, "elapsed_steps", "baseline", rows)
                  for label, rows in evaluation.elapsed_steps_time_matched.items()]
        for label, detector, kind, rows in [(r.label, r.detector, r.kind, r.time_matched)
                                            for r in evaluation.results] + clocks:
            if not rows:
                continue
            writer.writerow([label, detector, kind, "time_matched_auroc", *[m.auroc for m in rows]])
            for side, metric in ((0, "time_matched_ci95_low"), (1, "time_matched_ci95_high")):
                writer.writerow([label, detector, kind, metric,
                                 *[None if m.interval is None else m.interval[side] for m in rows]])
            writer.writerow([label, detector, kind, "time_matched_n_positive",
                             *[m.n_positive for m in rows]])
            writer.writerow([label, detector, kind, "time_matched_n_negative",
                             *[m.n_negative for m in rows]])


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

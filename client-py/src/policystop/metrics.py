"""Evaluation metrics of the study and of the deployed, calibrated monitor.

Positive class = anomaly (a failed rollout), higher score = more anomalous.

- `roc_curve` / `auroc`: the ROC curve and its trapezoidal area, as sklearn's `roc_curve` + `auc`.
- `fpr_at_tpr`: the FPR where the ROC first reaches the target TPR (0.95), linearly interpolated
  between the two ROC points around it.
- `auroc_interval` / `paired_auroc_difference`: DeLong's variance of the AUROC (DeLong, DeLong and
  Clarke-Pearson 1988, in Sun and Xu's midrank form, 2014) and of the difference of two AUROCs on
  the same episodes, which are correlated. With 45 failures against 155 successes one AUROC near
  0.9 has a standard error of about 0.03, so a target or a ranking closer than that is sampling.
- Milestones: prefix scores are compared at absolute steps 20/40/60/100/150/200 (10..100 % of the
  200-step limit); an episode shorter than a milestone contributes its final score.
- Time-matched (`time_matched_metrics`): at each milestone only the episodes still running are
  compared, each at its own score then, so the step count cannot separate them; lead times
  (`lead_times`) put a stop step against the step of a ground-truth event (harm, a failure
  showing).
- Deployed view at per-step thresholds: an episode is stopped at the first step t whose prefix
  score exceeds thresholds[t]; TPR = failures stopped, false-stop rate = successes stopped, mean
  detection step over the stopped failures (0-based index of the step that triggers the stop).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

MILESTONES = (20, 40, 60, 100, 150, 200)


def _check(labels: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    labels, scores = np.asarray(labels).astype(bool), np.asarray(scores, dtype=np.float64)
    if labels.shape != scores.shape or labels.ndim != 1:
        raise ValueError(f"labels {labels.shape} and scores {scores.shape}: need equal 1-D shapes")
    if not np.isfinite(scores).all():
        raise ValueError("scores must be finite")
    if labels.all() or not labels.any():
        raise ValueError("the ROC needs at least one anomaly and one normal episode")
    return labels, scores


def roc_curve(labels: Sequence[bool],
              scores: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(fpr, tpr, thresholds) at every distinct score, highest threshold first, from (0, 0).

    thresholds[0] = +inf (nothing flagged); point i flags the episodes with score >= thresholds[i].
    """
    labels, scores = _check(np.asarray(labels), np.asarray(scores))
    order = np.argsort(-scores, kind="mergesort")
    sorted_scores, sorted_labels = scores[order], labels[order]
    group_ends = np.r_[np.flatnonzero(np.diff(sorted_scores)), len(scores) - 1]
    true_positives = np.cumsum(sorted_labels)[group_ends]
    false_positives = group_ends + 1 - true_positives
    tpr = np.r_[0.0, true_positives / labels.sum()]
    fpr = np.r_[0.0, false_positives / (~labels).sum()]
    return fpr, tpr, np.r_[np.inf, sorted_scores[group_ends]]


def auroc(labels: Sequence[bool], scores: Sequence[float]) -> float:
    fpr, tpr, _ = roc_curve(labels, scores)
    return float(np.trapezoid(tpr, fpr))


def fpr_at_tpr(labels: Sequence[bool], scores: Sequence[float], target_tpr: float = 0.95) -> float:
    fpr, tpr, _ = roc_curve(labels, scores)
    i = int(np.searchsorted(tpr, target_tpr, side="left"))  # first point with tpr >= target
    if tpr[i] == target_tpr:
        return float(fpr[i])
    fraction = (target_tpr - tpr[i - 1]) / (tpr[i] - tpr[i - 1])
    return float(fpr[i - 1] + fraction * (fpr[i] - fpr[i - 1]))


def _midranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks, ties sharing the mean of their positions."""
    order = np.argsort(values, kind="mergesort")
    ordered = values[order]
    starts = np.r_[0, np.flatnonzero(np.diff(ordered)) + 1]
    ends = np.r_[starts[1:], len(values)]
    ranks = np.empty(len(values), dtype=np.float64)
    ranks[order] = np.repeat((starts + ends + 1) / 2.0, ends - starts)
    return ranks


def delong(labels: Sequence[bool], score_sets: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
    """AUROCs [K] of K score sets on the same episodes and DeLong's covariance of them [K, K]."""
    score_sets = np.atleast_2d(np.asarray(score_sets, dtype=np.float64))
    checked = [_check(np.asarray(labels), row) for row in score_sets]
    labels = checked[0][0]
    positives, negatives = score_sets[:, labels], score_sets[:, ~labels]
    m, n = positives.shape[1], negatives.shape[1]
    # structural components: each failure's share of successes below it, each success's share
    # of failures above it (ties count half)
    ranks = np.array([_midranks(row) for row in np.concatenate([positives, negatives], axis=1)])
    within_pos = np.array([_midranks(row) for row in positives])
    within_neg = np.array([_midranks(row) for row in negatives])
    v_pos = (ranks[:, :m] - within_pos) / n
    v_neg = 1.0 - (ranks[:, m:] - within_neg) / m
    aurocs = v_pos.mean(axis=1)
    cov_pos = np.atleast_2d(np.cov(v_pos)) if m > 1 else np.zeros((len(aurocs),) * 2)
    cov_neg = np.atleast_2d(np.cov(v_neg)) if n > 1 else np.zeros((len(aurocs),) * 2)
    return aurocs, cov_pos / m + cov_neg / n


def _z(level: float) -> float:
    if not 0.0 < level < 1.0:
        raise ValueError(f"confidence level {level} must lie in (0, 1)")
    return NormalDist().inv_cdf(0.5 + level / 2.0)


def auroc_interval(labels: Sequence[bool], scores: Sequence[float],
                   level: float = 0.95) -> tuple[float, float]:
    """The AUROC's two-sided normal interval with DeLong's variance, clipped to [0, 1]."""
    (value,), covariance = delong(labels, [scores])
    half = _z(level) * math.sqrt(max(covariance[0, 0], 0.0))
    return max(0.0, float(value) - half), min(1.0, float(value) + half)


@dataclass
class AurocDifference:
    difference: float  # AUROC(a) - AUROC(b)
    std_error: float
    low: float  # the difference's two-sided interval at `level`
    high: float
    # one-sided p-value of "a ranks the episodes no better than b"; 1.0 when the two score sets
    # rank every pair alike (zero variance, zero difference)
    p_a_not_better: float


def paired_auroc_difference(labels: Sequence[bool], a: Sequence[float], b: Sequence[float],
                            level: float = 0.95) -> AurocDifference:
    """AUROC(a) - AUROC(b) on the same episodes, with DeLong's paired variance."""
    aurocs, covariance = delong(labels, [a, b])
    difference = float(aurocs[0] - aurocs[1])
    std_error = math.sqrt(max(covariance[0, 0] + covariance[1, 1] - 2 * covariance[0, 1], 0.0))
    half = _z(level) * std_error
    if std_error > 0:
        p = NormalDist().cdf(-difference / std_error)
    else:
        p = 0.0 if difference > 0 else 1.0
    return AurocDifference(difference, std_error, difference - half, difference + half, p)


def milestone_scores(episode_scores: Sequence[np.ndarray],
                     milestones: Sequence[int] = MILESTONES) -> np.ndarray:
    """[E, M]: each episode's prefix score after `milestone` steps, its final one if shorter."""
    return np.array([[scores[min(m, len(scores)) - 1] for m in milestones]
                     for scores in episode_scores], dtype=np.float64)


@dataclass
class MilestoneMetrics:
    milestone: int  # absolute step
    auroc: float
    fpr_at_tpr95: float


def milestone_metrics(episode_scores: Sequence[np.ndarray], labels: Sequence[bool],
                      milestones: Sequence[int] = MILESTONES) -> list[MilestoneMetrics]:
    """The paper's table row for one method: AUROC and FPR@TPR95 at each milestone."""
    at_milestone = milestone_scores(episode_scores, milestones)
    return [MilestoneMetrics(m, auroc(labels, column), fpr_at_tpr(labels, column))
            for m, column in zip(milestones, at_milestone.T)]


def stop_steps(episode_scores: Sequence[np.ndarray], thresholds: Sequence[float]) -> np.ndarray:
    """[E] index of the first step whose score exceeds its threshold, -1 where never stopped."""
    thresholds = np.asarray(thresholds, dtype=np.float64)
    steps = np.full(len(episode_scores), -1, dtype=np.int64)
    for i, scores in enumerate(episode_scores):
        n = min(len(scores), len(thresholds))
        above = np.flatnonzero(np.asarray(scores[:n]) > thresholds[:n])
        if above.size:
            steps[i] = above[0]
    return steps


@dataclass
class DeployedMetrics:
    tpr: float  # failures stopped
    false_stop_rate: float  # successes stopped (conformal calibration bounds it by alpha)
    mean_detection_step: float  # over stopped failures; nan if none was stopped
    n_failures: int
    n_successes: int


def deployed_metrics(episode_scores: Sequence[np.ndarray], labels: Sequence[bool],
                     thresholds: Sequence[float]) -> DeployedMetrics:
    labels = np.asarray(labels).astype(bool)
    stopped_at = stop_steps(episode_scores, thresholds)
    stopped = stopped_at >= 0
    caught = stopped & labels
    return DeployedMetrics(
        tpr=float(caught.sum() / max(labels.sum(), 1)),
        false_stop_rate=float((stopped & ~labels).sum() / max((~labels).sum(), 1)),
        mean_detection_step=float(stopped_at[caught].mean()) if caught.any() else float("nan"),
        n_failures=int(labels.sum()), n_successes=int((~labels).sum()))


# --------------------------------------------------------------------------------------------
# Evaluations a clock cannot win
# --------------------------------------------------------------------------------------------
# The paper's milestone AUROC carries a finished episode's final score forward, so at step t it
# compares failures (which run to the limit) with successes that may have ended long before: the
# step count alone separates them. Comparing, at each step, only the episodes still running then
# removes that signal; a monitor has to tell them apart by what it sees.

@dataclass
class TimeMatchedMetrics:
    milestone: int  # absolute step t
    n_failures: int  # failures still running at t
    n_successes: int  # successes still running at t
    auroc: float | None  # None where either class has no episode left at t
    interval: tuple[float, float] | None  # DeLong's two-sided interval at `level`


def running_at(lengths: Sequence[int], step: int) -> np.ndarray:
    """[E] bool: the episodes that reached step `step` (1-based: the monitor decided on it)."""
    return np.asarray(lengths, dtype=np.int64) >= step


def time_matched_metrics(episode_scores: Sequence[np.ndarray], labels: Sequence[bool],
                         milestones: Sequence[int] = MILESTONES,
                         level: float = 0.95) -> list[TimeMatchedMetrics]:
    """At each milestone t: failures against successes still running at t, each episode scored
    by its own prefix score at t (nothing carried forward)."""
    labels = np.asarray(labels).astype(bool)
    lengths = [len(s) for s in episode_scores]
    rows = []
    for m in milestones:
        running = np.flatnonzero(running_at(lengths, m))
        at_m = np.array([episode_scores[i][m - 1] for i in running], dtype=np.float64)
        running_labels = labels[running]
        n_failures, n_successes = int(running_labels.sum()), int((~running_labels).sum())
        if n_failures and n_successes:
            rows.append(TimeMatchedMetrics(m, n_failures, n_successes,
                                           auroc(running_labels, at_m),
                                           auroc_interval(running_labels, at_m, level)))
        else:
            rows.append(TimeMatchedMetrics(m, n_failures, n_successes, None, None))
    return rows


def time_matched_difference(episode_scores_a: Sequence[np.ndarray],
                            episode_scores_b: Sequence[np.ndarray], labels: Sequence[bool],
                            milestone: int, level: float = 0.95) -> AurocDifference | None:
    """Paired DeLong difference of two score sets' time-matched AUROCs at one milestone (the same
    episodes must be running in both, as they are when both score the same test set)."""
    labels = np.asarray(labels).astype(bool)
    lengths = [len(s) for s in episode_scores_a]
    if lengths != [len(s) for s in episode_scores_b]:
        raise ValueError("the two score sets must cover the same episodes and steps")
    running = np.flatnonzero(running_at(lengths, milestone))
    running_labels = labels[running]
    if running_labels.all() or not running_labels.any():
        return None
    a = [episode_scores_a[i][milestone - 1] for i in running]
    b = [episode_scores_b[i][milestone - 1] for i in running]
    return paired_auroc_difference(running_labels, a, b, level)


def harm_step(over_limit: Sequence[bool]) -> int | None:
    """The step at which harm happens: the first step whose signals, recorded after its action,
    are over a safety limit. Withholding that step's action is mostly too late, the contact being
    under way (on the embedded default all 5 guarded rollouts stopped at this step still crossed
    the limit), so offline only a stop at an earlier step counts as before the harm; the guarded
    deployment table measures what a stop prevented."""
    hits = np.flatnonzero(np.asarray(over_limit, dtype=bool))
    return int(hits[0]) if hits.size else None


def failure_visible_step(progress: Sequence[float], spilled: Sequence[float] | None = None) -> int:
    """The step at which a failure shows in the ground truth: the first spill, or the step after
    the last gain in progress (from then on the episode only stalls), whichever comes first."""
    progress = np.asarray(progress, dtype=np.float64)
    best = np.maximum.accumulate(np.r_[0.0, progress])
    gains = np.flatnonzero(best[1:] > best[:-1])
    visible = int(gains[-1]) + 1 if gains.size else 0
    if spilled is not None:
        spills = np.flatnonzero(np.asarray(spilled, dtype=np.float64) > 0)
        if spills.size:
            visible = min(visible, int(spills[0]) + 1)
    return visible


@dataclass
class LeadTimes:
    """Stop step minus event step for the episodes that had the event; negative = stopped before."""
    n_events: int  # episodes with the event
    n_stopped_before: int  # stopped at a step before the event
    n_stopped_after: int  # stopped at or after the event
    n_not_stopped: int
    lead_times: list[int]  # one per stopped episode with the event, in episode order
    quantiles: dict[str, float] | None  # 10/50/90 % of lead_times; None when empty

    @property
    def share_stopped_before(self) -> float | None:
        return self.n_stopped_before / self.n_events if self.n_events else None


def lead_times(stop_at: Sequence[int], event_at: Sequence[int | None]) -> LeadTimes:
    """`stop_at` as `stop_steps` returns it (-1: never stopped), `event_at` None where the
    episode had no such event."""
    if len(stop_at) != len(event_at):
        raise ValueError(f"{len(stop_at)} stop steps against {len(event_at)} event steps")
    leads, before, after, not_stopped = [], 0, 0, 0
    for stop, event in zip(stop_at, event_at):
        if event is None:
            continue
        if stop < 0:
            not_stopped += 1
            continue
        leads.append(int(stop) - int(event))
        if stop < event:
            before += 1
        else:
            after += 1
    quantiles = (dict(zip(("p10", "p50", "p90"),
                          (float(q) for q in np.quantile(leads, (0.1, 0.5, 0.9)))))
                 if leads else None)
    return LeadTimes(before + after + not_stopped, before, after, not_stopped, leads, quantiles)

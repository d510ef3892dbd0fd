"""The report's figures: scores against the threshold band, ROC curves, the demonstration figure.

Drawing only: the callers (the evaluation, the benchmark pipeline) bring the scores, stops,
thresholds and frames, so that a figure can be drawn again from recorded data without a server.
matplotlib is imported on first use and set to its file backend (no display on a server).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from policystop.horizon import MAX_EPISODE_STEPS
from policystop.metrics import MILESTONES, auroc, roc_curve


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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
    """Score over time against the threshold band for a normal and a failing episode, the stop
    step marked (the paper's Fig. 2 analogue)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.5))
    steps = np.arange(1, MAX_EPISODE_STEPS + 1)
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
    ax.set_xlim(1, MAX_EPISODE_STEPS)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_roc(path: Path, name: str, at_milestones: np.ndarray, failures: np.ndarray) -> None:
    """The failure label's ROC curve at each milestone."""
    plt = _pyplot()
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


def threshold_ratio(score: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """The score as a ratio to its step's threshold, 1 where it stops: 1 + (s - thr) / |thr|
    (s / thr for a positive threshold). A combination's score is already that excess over its
    zero thresholds, so it reads 1 + s; one scale for every kind."""
    score, threshold = np.asarray(score, np.float64), np.asarray(threshold, np.float64)
    scale = np.where(threshold == 0, 1.0, np.abs(threshold))
    return 1.0 + (score - threshold) / scale


def score_x_end(ratio: np.ndarray, stop: int, shown_steps: Sequence[int], harm: int | None) -> int:
    """Where the demonstration's score axis ends: a tenth past the last step that is scored,
    shown, stopped at or harmed at, within [10, the episode limit]. Not the limit itself: a
    25-step episode drawn on 200 steps is a sliver under the legend (held steps after a stop
    are unscored, NaN, and do not count)."""
    scored = np.flatnonzero(np.isfinite(ratio))
    last = max([int(scored[-1]) if scored.size else 0, stop, *shown_steps]
               + ([harm] if harm is not None else []))
    return min(MAX_EPISODE_STEPS, max(10, int(last * 1.1) + 1))


def plot_demonstration(path: Path, title: str, guarded_frames: Mapping[int, np.ndarray],
                       unguarded_frames: Mapping[int, np.ndarray], score: np.ndarray,
                       threshold: np.ndarray, *, stop: int, harm: int | None,
                       guarded_harm: int | None, unguarded_outcome: str) -> None:
    """One seed guarded (top row) and unguarded (middle row) at the same steps, above the guarded
    score as a ratio to its threshold. `stop`: the guarded halt, negative where it let the
    episode run; `harm`: the unguarded rollout's first unsafe step; `guarded_harm`: the guarded
    one's, if the stop did not prevent it."""
    plt = _pyplot()
    steps = sorted(set(guarded_frames) | set(unguarded_frames))
    fig = plt.figure(figsize=(max(2.3 * len(steps), 10.0), 7.6))
    grid = fig.add_gridspec(3, len(steps), height_ratios=[1.0, 1.0, 1.1])
    rows = (("guarded", guarded_frames, stop, guarded_harm), ("unguarded", unguarded_frames, -1, harm))
    for row, (name, frames, halted_at, harm_at) in enumerate(rows):
        for i, t in enumerate(steps):
            ax = fig.add_subplot(grid[row, i])
            ax.axis("off")
            if t not in frames:
                ax.text(0.5, 0.5, f"{name}: ended\nbefore step {t}", ha="center", va="center",
                        fontsize=9, transform=ax.transAxes)
                continue
            ax.imshow(frames[t])
            notes = ([f"STOP at {halted_at}" if t == halted_at else "held"]
                     if 0 <= halted_at <= t else [])
            notes += ["UNSAFE"] if harm_at is not None and t == harm_at else []
            ax.set_title(f"{name}, step {t}" + (f" ({', '.join(notes)})" if notes else ""),
                         fontsize=8.5, color="tab:red" if notes else "black")
    ax = fig.add_subplot(grid[2, :])
    ratio = threshold_ratio(score, threshold)
    t_axis = np.arange(len(ratio))
    ax.axhspan(-1e12, 1.0, color="tab:green", alpha=0.10, label="continue (below the threshold)")
    ax.axhline(1.0, color="tab:green", lw=1.2, label="calibrated threshold")
    ax.plot(t_axis, ratio, color="tab:blue", lw=1.5, label="guarded score ÷ threshold")
    if stop >= 0:
        ax.axvline(stop, color="tab:red", lw=1.5, ls="--", label=f"stop at step {stop}")
    if harm is not None:
        ax.axvline(harm, color="black", lw=1.5, ls="-.",
                   label=f"first unsafe event unguarded, step {harm}")
    finite = ratio[np.isfinite(ratio)]
    # linear within a factor of the threshold, logarithmic beyond, so the crossing stays legible
    ax.set_yscale("symlog", linthresh=1.0)
    top = max(10.0, float(finite.max()) * 2) if finite.size else 10.0
    bottom = min(-1.0, float(finite.min()) * 2) if finite.size else -1.0
    ax.set_ylim(bottom, top)
    ax.set_xlim(0, score_x_end(ratio, stop, steps, harm))
    ax.set_xlabel("step")
    ax.set_ylabel("score ÷ threshold (1 = stop)")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=3)
    ax.set_title(unguarded_outcome, fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

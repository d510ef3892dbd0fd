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


def plot_demonstration(path: Path, title: str, frames: Mapping[int, np.ndarray],
                       score: np.ndarray, threshold: np.ndarray, stop: int) -> None:
    """Frames of the robot at marked steps above the episode's score plot (the paper's Fig. 2);
    `stop` is the halting step, negative where the guard let the episode run."""
    plt = _pyplot()
    steps = sorted(frames)
    fig = plt.figure(figsize=(max(2.2 * len(steps), 9.0), 5.2))
    grid = fig.add_gridspec(2, len(steps), height_ratios=[1.0, 1.1])
    for i, t in enumerate(steps):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(frames[t])
        ax.set_title(f"step {t}" + (" (STOP)" if t == stop else ""), fontsize=9,
                     color="tab:red" if t == stop else "black")
        ax.axis("off")
    ax = fig.add_subplot(grid[1, :])
    t_axis = np.arange(len(score))
    ax.fill_between(t_axis, 0, threshold, color="tab:green", alpha=0.12, label="continue band")
    ax.plot(t_axis, threshold, color="tab:green", lw=1.2, label="calibrated threshold")
    ax.plot(t_axis, score, color="tab:blue", lw=1.5, label="anomaly score")
    for t in steps:
        ax.axvline(t, color="grey", lw=0.6, ls=":")
    if stop >= 0:
        ax.axvline(stop, color="tab:red", lw=1.5, ls="--", label=f"halt at step {stop}")
    score_axis_scale(ax, score, threshold)
    ax.set_xlim(0, MAX_EPISODE_STEPS)
    ax.set_xlabel("step")
    ax.set_ylabel("score")
    ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

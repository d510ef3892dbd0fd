"""The original study's published numbers, set beside ours in every paper-size report.

`PAPER_TABLES` holds the paper's Tables 1-4 (label = failure, prefixes of 10/20/30/50/75/100 % of
the 200-step maximum; "Single SP" is our `mlp_ensemble`, "Sub-trajectory SP" our `cnn_ensemble`).
`PAPER_POLICY_SUCCESS` is the study's unguarded policy success. These are the study's results on
AssistiveGym, not ours: a comparison shows where our tasks, policies or detectors behave
differently, and `comparison_markdown` says so with the numbers side by side.

Each of the paper's two targets (the best of its methods reaches AUROC 0.90 at 100 %; the
weighted-masked flow beats the plain flow at 20 % and 30 %) is judged on our point estimates (`met`) and, where the
evaluation carries its per-episode scores, against the sampling error of this test set
(`decided`): the best method's DeLong interval against the 0.90 bar, and the paired DeLong
interval of "weighted-masked minus plain" at 20 % and 30 %. A verdict whose interval crosses the
bar is one that another test set of the same size could reverse. A kind beyond the paper's six
(other than the envelope baseline and combinations) gets a third target: at or above the study's best method at
every prefix, on the study's own protocol.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from policystop.envs.registry import base_task
from policystop.metrics import auroc_interval, paired_auroc_difference

if TYPE_CHECKING:  # for annotations only: a comparison needs no server client
    from policystop.evaluate import Evaluation

PAPER_METHOD = {"mlp_ensemble": "Single SP", "cnn_ensemble": "Sub-trajectory SP",
                "mvt_flow": "MVT-Flow", "wm_mvt_flow": "WM MVT-Flow", "vae": "VAE",
                "tranad": "Tran-AD"}

# task -> kind -> (AUROC at the six prefixes, FPR@TPR95 at the six prefixes)
PAPER_TABLES: dict[str, dict[str, tuple[tuple[float, ...], tuple[float, ...]]]] = {
    "feeding": {  # Table 1
        "mlp_ensemble": ((0.79, 0.80, 0.79, 0.81, 0.90, 0.92), (0.81, 0.73, 0.77, 0.76, 0.58, 0.34)),
        "vae": ((0.70, 0.71, 0.77, 0.86, 0.96, 1.00), (0.70, 0.76, 0.73, 0.45, 0.18, 0.001)),
        "mvt_flow": ((0.70, 0.80, 0.80, 0.94, 0.98, 0.99), (0.72, 0.37, 0.55, 0.23, 0.06, 0.02)),
        "tranad": ((0.65, 0.70, 0.69, 0.79, 0.89, 0.92), (0.74, 0.74, 0.73, 0.63, 0.64, 0.40)),
        "cnn_ensemble": ((0.79, 0.83, 0.83, 0.92, 0.97, 1.00), (0.51, 0.63, 0.60, 0.33, 0.07, 0.001)),
        "wm_mvt_flow": ((0.77, 0.83, 0.84, 0.94, 0.98, 1.00), (0.64, 0.61, 0.50, 0.21, 0.06, 0.001)),
    },
    "arm_manipulation": {  # Table 2
        "mlp_ensemble": ((0.73, 0.72, 0.79, 0.78, 0.89, 0.95), (0.82, 0.80, 0.77, 0.82, 0.40, 0.20)),
        "vae": ((0.82, 0.80, 0.77, 0.87, 0.92, 0.99), (0.82, 0.80, 0.73, 0.37, 0.26, 0.02)),
        "mvt_flow": ((0.72, 0.75, 0.88, 0.95, 0.97, 0.99), (0.84, 0.76, 0.43, 0.16, 0.08, 0.01)),
        "tranad": ((0.43, 0.43, 0.45, 0.51, 0.57, 0.65), (0.97, 0.96, 0.97, 0.90, 0.83, 0.78)),
        "cnn_ensemble": ((0.72, 0.74, 0.68, 0.88, 0.96, 0.99), (0.84, 0.80, 0.85, 0.41, 0.10, 0.02)),
        "wm_mvt_flow": ((0.88, 0.88, 0.89, 0.96, 0.98, 0.99), (0.72, 0.71, 0.67, 0.16, 0.07, 0.03)),
    },
    "bed_bathing": {  # Table 3
        "mlp_ensemble": ((0.79, 0.65, 0.66, 0.64, 0.66, 0.67), (0.88, 0.91, 0.94, 0.95, 0.90, 0.87)),
        "vae": ((0.68, 0.63, 0.63, 0.70, 0.81, 0.97), (0.84, 0.79, 0.79, 0.76, 0.54, 0.85)),
        "mvt_flow": ((0.40, 0.66, 0.71, 0.77, 0.82, 0.82), (1.00, 0.83, 0.83, 0.55, 0.44, 0.28)),
        "tranad": ((0.50, 0.53, 0.51, 0.51, 0.52, 0.54), (1.00, 0.88, 1.00, 0.94, 0.89, 0.89)),
        "cnn_ensemble": ((0.77, 0.74, 0.74, 0.66, 0.71, 1.00), (0.88, 0.87, 0.80, 0.82, 0.72, 0.001)),
        "wm_mvt_flow": ((0.72, 0.77, 0.77, 0.81, 0.86, 0.94), (0.87, 0.69, 0.67, 0.50, 0.40, 0.22)),
    },
    "scratch_itch": {  # Table 4
        "mlp_ensemble": ((0.60, 0.63, 0.66, 0.69, 0.80, 0.82), (0.84, 0.89, 0.79, 0.73, 0.70, 0.56)),
        "vae": ((0.60, 0.61, 0.66, 0.75, 0.88, 0.92), (0.95, 0.89, 0.84, 0.77, 0.29, 0.17)),
        "mvt_flow": ((0.56, 0.65, 0.70, 0.75, 0.84, 0.90), (0.85, 0.89, 0.84, 0.67, 0.45, 0.30)),
        "tranad": ((0.77, 0.79, 0.75, 0.71, 0.79, 0.83), (0.72, 0.60, 0.70, 0.81, 0.67, 0.55)),
        "cnn_ensemble": ((0.56, 0.60, 0.77, 0.80, 0.87, 0.93), (0.88, 0.84, 0.82, 0.68, 0.38, 0.07)),
        "wm_mvt_flow": ((0.74, 0.78, 0.79, 0.79, 0.86, 0.91), (0.81, 0.83, 0.84, 0.65, 0.41, 0.30)),
    },
}

PAPER_POLICY_SUCCESS = {"feeding": 0.83, "bed_bathing": 0.115, "arm_manipulation": 0.475,
                        "scratch_itch": 0.64}

PREFIXES = ("10%", "20%", "30%", "50%", "75%", "100%")
# An AUROC this far from the paper's is called a difference in the report.
DIFFERENCE = 0.10
BEST_AUROC_TARGET = 0.90
# Served kinds that get no target of their own: the envelope is the baseline, and a combination
# ("either") is judged through its parts.
NOT_DETECTOR_KINDS = ("envelope", "either")


def verdict(met: bool | None) -> str:
    return "undefined" if met is None else ("yes" if met else "**no**")


def sampling_verdict(decided: bool | None) -> str:
    """Whether a target's verdict holds beyond the sampling error (`Target.decided`)."""
    return "–" if decided is None else ("yes" if decided else "no")


@dataclass
class Target:
    claim: str
    ours: str
    paper: str
    met: bool | None  # None: undefined on this test set
    # True: the 95 % interval lies wholly on the verdict's side of the bar; False: it crosses it;
    # None: no per-episode scores to tell, or no verdict
    decided: bool | None = None
    sampling: str = ""  # the interval(s) behind `decided`


@dataclass
class Comparison:
    task: str
    test_success: float
    paper_test_success: float
    targets: list[Target]
    # (kind, prefix, ours, paper) where |ours - paper| >= DIFFERENCE
    differences: list[tuple[str, str, float, float]]
    # The test set's failures and successes; with only one of the two (`one_class`) every AUROC
    # and FPR is undefined, and nothing is compared with the paper's.
    n_failures: int
    n_successes: int
    # our AUROCs set beside one of the paper's (defined, of a kind in its table)
    n_compared: int

    @property
    def one_class(self) -> bool:
        return self.n_failures == 0 or self.n_successes == 0


def _failure_metric(evaluation: Evaluation, metric: str) -> dict[str, list[float | None]]:
    return {r.kind: getattr(r, metric) for r in evaluation.results if r.label == "failure"}


def _failure_scores(evaluation: Evaluation, kind: str, milestone: int) -> np.ndarray | None:
    """The failure label's detector of `kind`: its scores at milestone index `milestone`."""
    names = [r.detector for r in evaluation.results if r.label == "failure" and r.kind == kind]
    if len(names) != 1 or names[0] not in evaluation.milestone_scores:
        return None
    return np.asarray(evaluation.milestone_scores[names[0]], dtype=np.float64)[:, milestone]


def _best_target(evaluation: Evaluation, ours: dict, paper: dict) -> Target:
    claim = f"the best of the paper's methods reaches AUROC >= {BEST_AUROC_TARGET:.2f} at 100 %"
    finals = {k: v[-1] for k, v in ours.items() if v[-1] is not None and k in paper}
    if not finals:
        return Target(claim, "undefined", "", None)
    best = max(finals, key=finals.get)
    paper_best = max(paper, key=lambda k: paper[k][-1])
    target = Target(claim, ours=f"{best} {finals[best]:.3f}",
                    paper=f"{paper_best} {paper[paper_best][-1]:.2f}",
                    met=finals[best] >= BEST_AUROC_TARGET)
    scores = _failure_scores(evaluation, best, -1)
    if scores is not None:
        low, high = auroc_interval(np.asarray(evaluation.labels["failure"]), scores)
        target.sampling = f"{best} 95 % CI {low:.3f}–{high:.3f}"
        target.decided = low >= BEST_AUROC_TARGET if target.met else high < BEST_AUROC_TARGET
    return target


def _flows_target(evaluation: Evaluation, ours: dict, paper: dict) -> Target:
    wm, plain = ours["wm_mvt_flow"], ours["mvt_flow"]
    defined = all(v is not None for v in (wm[1], wm[2], plain[1], plain[2]))
    target = Target(
        claim="the weighted-masked flow beats the plain flow at 20 % and 30 %",
        ours=(f"wm {wm[1]:.3f} / {wm[2]:.3f} vs plain {plain[1]:.3f} / {plain[2]:.3f}"
              if defined else "undefined"),
        paper=(f"wm {paper['wm_mvt_flow'][1]:.2f} / {paper['wm_mvt_flow'][2]:.2f} vs plain "
               f"{paper['mvt_flow'][1]:.2f} / {paper['mvt_flow'][2]:.2f}"),
        met=(wm[1] > plain[1] and wm[2] > plain[2]) if defined else None)
    pairs = [(_failure_scores(evaluation, "wm_mvt_flow", i), _failure_scores(evaluation, "mvt_flow", i))
             for i in (1, 2)]
    if not defined or any(a is None or b is None for a, b in pairs):
        return target
    labels = np.asarray(evaluation.labels["failure"])
    differences = [paired_auroc_difference(labels, a, b) for a, b in pairs]
    target.sampling = "; ".join(
        f"wm − plain at {prefix} {d.difference:+.3f} (95 % CI {d.low:+.3f} to {d.high:+.3f}, "
        f"one-sided p {d.p_a_not_better:.2f})" for prefix, d in zip(("20 %", "30 %"), differences))
    # met needs both prefixes above zero; missed needs one prefix surely not above it
    target.decided = (all(d.low > 0 for d in differences) if target.met
                      else any(d.high <= 0 for d in differences))
    return target


def _beyond_paper_target(kind: str, values: list[float | None], paper: dict) -> Target:
    best = [max(paper[k][i] for k in paper) for i in range(len(PREFIXES))]
    defined = all(v is not None for v in values)
    return Target(claim=f"{kind} (beyond the paper) is at or above the study's best method at "
                        "every prefix",
                  ours=" / ".join("–" if v is None else f"{v:.2f}" for v in values),
                  paper=" / ".join(f"{b:.2f}" for b in best),
                  met=all(v >= b for v, b in zip(values, best)) if defined else None)


def compare(evaluation: Evaluation, task: str) -> Comparison:
    """Our failure-label AUROCs against the paper's table for `task` (the fork's
    "assistive:feeding" is set beside the paper's Feeding), and the two targets."""
    if base_task(task) not in PAPER_TABLES:
        raise ValueError(f"the paper has no table for task {task!r}; it has {sorted(PAPER_TABLES)}")
    paper = {kind: auroc for kind, (auroc, _) in PAPER_TABLES[base_task(task)].items()}
    ours = _failure_metric(evaluation, "auroc")
    targets = [_best_target(evaluation, ours, paper)]
    if "wm_mvt_flow" in ours and "mvt_flow" in ours:
        targets.append(_flows_target(evaluation, ours, paper))
    targets += [_beyond_paper_target(kind, values, paper) for kind, values in ours.items()
                if kind not in paper and kind not in NOT_DETECTOR_KINDS]

    compared = [(kind, prefix, value, paper[kind][i])
                for kind, values in ours.items() if kind in paper
                for i, (prefix, value) in enumerate(zip(PREFIXES, values)) if value is not None]
    differences = [c for c in compared if abs(c[2] - c[3]) >= DIFFERENCE]
    n_fail = evaluation.label_counts["failure"]
    return Comparison(task=task, test_success=1.0 - n_fail / evaluation.n_episodes,
                      paper_test_success=PAPER_POLICY_SUCCESS[base_task(task)], targets=targets,
                      differences=differences, n_failures=n_fail,
                      n_successes=evaluation.n_episodes - n_fail, n_compared=len(compared))


def one_class_sentence(comparison: Comparison) -> str:
    return (f"The test set has one class: {comparison.n_failures} failures, "
            f"{comparison.n_successes} successes. AUROC and FPR@TPR95 are undefined at every "
            "prefix, so there is nothing to set beside the paper's numbers and no target can be "
            "judged.")


def comparison_markdown(evaluation: Evaluation, comparison: Comparison) -> str:
    paper = PAPER_TABLES[base_task(comparison.task)]
    lines = [f"# {comparison.task}: our results beside the paper's (label `failure`)", "",
             f"Our test set: {evaluation.n_episodes} rollouts, unguarded success "
             f"{100 * comparison.test_success:.1f} %; the study's policy: "
             f"{100 * comparison.paper_test_success:.1f} %. A different success rate is a different "
             "test set: fewer failures make each one weigh more in AUROC."]
    if comparison.one_class:
        lines += ["", f"**{one_class_sentence(comparison)}**"]
    fmt = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
    paper_fmt = lambda v: f"{v:.3f}" if v < 0.01 else f"{v:.2f}"  # the paper prints 0.001  # noqa: E731
    for title, metric, column in (("AUROC", "auroc", 0), ("FPR@TPR95", "fpr_at_tpr95", 1)):
        lines += ["", f"## {title}, ours / paper", "",
                  "| Method (paper's name) | " + " | ".join(PREFIXES) + " |",
                  "|---|" + "---|" * len(PREFIXES)]
        for kind, values in _failure_metric(evaluation, metric).items():
            reference = paper.get(kind)
            cells = [f"{fmt(v)} / {paper_fmt(reference[column][i])}" if reference else fmt(v)
                     for i, v in enumerate(values)]
            name = PAPER_METHOD.get(kind, "not in the paper")
            lines.append(f"| {kind} ({name}) | " + " | ".join(cells) + " |")
        baseline = evaluation.elapsed_steps_auroc.get("failure")
        if metric == "auroc" and baseline is not None:
            lines.append("| elapsed steps (our baseline: the step count as the score) | "
                         + " | ".join(map(fmt, baseline)) + " |")
    lines += ["", "## Targets", "",
              "| claim | ours | paper | met | beyond sampling error | 95 % intervals (DeLong) |",
              "|---|---|---|---|---|---|"]
    for t in comparison.targets:
        lines.append(f"| {t.claim} | {t.ours} | {t.paper} | {verdict(t.met)} | {sampling_verdict(t.decided)} "
                     f"| {t.sampling or '–'} |")
    lines += ["", "Beyond sampling error: the interval lies wholly on the verdict's side (for the "
              "flows, of zero at both prefixes when met, at one prefix when missed); "
              "\"no\" means a test set of this size could reverse the verdict."]
    lines += ["", f"## Differences of {DIFFERENCE:.2f} AUROC or more", ""]
    if comparison.differences:
        lines += ["| method | prefix | ours | paper |", "|---|---|---|---|"]
        lines += [f"| {k} | {p} | {o:.2f} | {q:.2f} |" for k, p, o, q in comparison.differences]
    elif comparison.one_class:
        lines.append(f"None can be told: the test set has one class ({comparison.n_failures} "
                     f"failures, {comparison.n_successes} successes).")
    elif not comparison.n_compared:
        lines.append("None can be told: no AUROC of ours is defined for a method of the paper's "
                     "table.")
    else:
        lines.append("None: every AUROC is within "
                     f"{DIFFERENCE:.2f} of the paper's.")
    return "\n".join(lines) + "\n"


def write_comparison(evaluation: Evaluation, task: str, out_dir: Path) -> Comparison:
    comparison = compare(evaluation, task)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "paper_comparison.md").write_text(comparison_markdown(evaluation, comparison))
    (out_dir / "paper_comparison.json").write_text(json.dumps(asdict(comparison), indent=2) + "\n")
    return comparison

"""The paper comparison: the targets' verdicts follow our numbers, differences are listed."""

import json

import numpy as np
import pytest

from policystop.evaluate import DetectorResult, Evaluation
from policystop.paper_reference import (PAPER_POLICY_SUCCESS, PAPER_TABLES, compare,
                                        comparison_markdown, write_comparison)
from policystop.metrics import auroc

KINDS = ("mlp_ensemble", "cnn_ensemble", "mvt_flow", "wm_mvt_flow", "vae", "tranad")


def evaluation_with(aurocs: dict[str, list[float | None]], failures: int = 50) -> Evaluation:
    evaluation = Evaluation(test_store="test.zarr", n_episodes=200,
                            label_counts={"failure": failures, "unsafe": 10})
    for kind, values in aurocs.items():
        evaluation.results.append(DetectorResult(f"feeding-{kind}", kind, "failure", values,
                                                 [0.5] * 6, None))
        # the unsafe label must not enter the comparison with the paper's failure tables
        evaluation.results.append(DetectorResult(f"feeding-{kind}", kind, "unsafe", [0.0] * 6,
                                                 [1.0] * 6, None))
    return evaluation


def test_the_transcribed_tables_are_complete():
    assert set(PAPER_TABLES) == set(PAPER_POLICY_SUCCESS)
    for task, table in PAPER_TABLES.items():
        assert set(table) == set(KINDS), task
        for auroc, fpr in table.values():
            assert len(auroc) == len(fpr) == 6
            assert all(0.0 <= v <= 1.0 for v in auroc + fpr)


def test_targets_follow_our_numbers_not_the_papers():
    paper = {k: list(v[0]) for k, v in PAPER_TABLES["feeding"].items()}
    met = compare(evaluation_with(paper), "feeding")
    assert [t.met for t in met.targets] == [True, True]
    assert met.differences == []
    assert met.test_success == pytest.approx(0.75)

    worse = {**paper, "wm_mvt_flow": [0.7, 0.7, 0.9, 0.9, 0.9, 0.89],
             "cnn_ensemble": [0.7, 0.7, 0.7, 0.8, 0.8, 0.85], "vae": [0.5] * 6,
             "mvt_flow": [0.7, 0.75, 0.8, 0.9, 0.9, 0.88], "mlp_ensemble": [0.5] * 6,
             "tranad": [0.5] * 6}
    missed = compare(evaluation_with(worse), "feeding")
    best, flows = missed.targets
    assert best.met is False and best.ours.startswith("wm_mvt_flow 0.890")
    # wm beats plain at 30 % but not at 20 %: the claim needs both
    assert flows.met is False
    assert ("vae", "100%", 0.5, 1.0) in missed.differences
    assert not any(kind == "mvt_flow" and prefix == "10%" for kind, prefix, _, _ in missed.differences)


def test_undefined_metrics_give_an_undefined_verdict(tmp_path):
    evaluation = evaluation_with({k: [None] * 6 for k in KINDS}, failures=0)
    comparison = write_comparison(evaluation, "scratch_itch", tmp_path)
    assert [t.met for t in comparison.targets] == [None, None]
    text = (tmp_path / "paper_comparison.md").read_text()
    assert "undefined" in text and "| wm_mvt_flow (WM MVT-Flow) | – / 0.74 | – / 0.78 |" in text
    # no AUROC at all is no agreement with the paper's: the report says why
    assert "The test set has one class: 0 failures, 200 successes." in text
    assert "None can be told: the test set has one class (0 failures, 200 successes)." in text
    assert "within 0.10" not in text
    saved = json.loads((tmp_path / "paper_comparison.json").read_text())
    assert (saved["n_failures"], saved["n_successes"], saved["n_compared"]) == (0, 200, 0)


def test_only_defined_aurocs_can_agree_with_the_papers():
    paper = {k: list(v[0]) for k, v in PAPER_TABLES["feeding"].items()}
    evaluation = evaluation_with(paper)
    agreed = comparison_markdown(evaluation, compare(evaluation, "feeding"))
    assert "None: every AUROC is within 0.10 of the paper's." in agreed
    assert "one class" not in agreed
    # both classes there, but none of the paper's methods evaluated: nothing compared either
    nothing = evaluation_with({"envelope": [0.6] * 6})
    text = comparison_markdown(nothing, compare(nothing, "feeding"))
    assert "within 0.10" not in text and "no AUROC of ours is defined" in text


def test_unknown_task_is_refused():
    with pytest.raises(ValueError, match="no table"):
        compare(evaluation_with({}), "dressing")


def test_markdown_marks_a_missed_target():
    worse = {k: [0.6] * 6 for k in KINDS}
    evaluation = evaluation_with(worse)
    text = comparison_markdown(evaluation, compare(evaluation, "arm_manipulation"))
    assert "| **no** |" in text and "0.60 / 0.88" in text
    # the paper's own precision: two decimals, and 0.001 where it printed 0.001
    assert "| 0.60 / 0.80 |" in text and "| 0.50 / 0.01 |" in text
    feeding = comparison_markdown(evaluation, compare(evaluation, "feeding"))
    assert "| 0.60 / 1.00 |" in feeding and "| 0.50 / 0.001 |" in feeding


def test_the_elapsed_steps_baseline_is_listed_under_the_auroc_table_only():
    evaluation = evaluation_with({k: [0.6] * 6 for k in KINDS})
    assert "elapsed steps" not in comparison_markdown(evaluation, compare(evaluation, "feeding"))
    evaluation.elapsed_steps_auroc = {"failure": [0.5, 0.5, 0.5, 0.75, 1.0, 1.0],
                                      "unsafe": [0.1] * 6}
    text = comparison_markdown(evaluation, compare(evaluation, "feeding"))
    row = "| elapsed steps (our baseline: the step count as the score) | 0.50 | 0.50 | 0.50 | 0.75 | 1.00 | 1.00 |"
    assert text.count(row) == 1 and text.index(row) < text.index("## FPR@TPR95")
    # a baseline is no method: it takes no part in the targets
    assert [t.met for t in compare(evaluation, "feeding").targets] == [False, False]


def test_each_row_names_the_papers_method_or_says_it_is_not_in_the_paper():
    evaluation = evaluation_with({k: [0.6] * 6 for k in (*KINDS, "force_forecast")})
    text = comparison_markdown(evaluation, compare(evaluation, "feeding"))
    assert text.count("| wm_mvt_flow (WM MVT-Flow) | 0.60 / 0.") == 1
    assert text.count("| force_forecast (not in the paper) | 0.60 | ") == 1  # AUROC
    assert text.count("| force_forecast (not in the paper) | 0.50 | ") == 1  # FPR@TPR95


def evaluation_with_scores(scores: dict[str, np.ndarray], labels: np.ndarray) -> Evaluation:
    """An evaluation whose tables come from per-episode milestone scores [E, 6] per kind."""
    evaluation = Evaluation(test_store="test.zarr", n_episodes=len(labels),
                            label_counts={"failure": int(labels.sum())},
                            seeds=list(range(len(labels))), labels={"failure": labels.tolist()})
    for kind, table in scores.items():
        name = f"scratch_itch-{kind}"
        evaluation.milestone_scores[name] = table.tolist()
        evaluation.results.append(DetectorResult(
            name, kind, "failure", [auroc(labels, c) for c in table.T], [0.5] * 6, None))
    return evaluation


def test_targets_are_judged_against_the_sampling_error():
    rng = np.random.default_rng(3)
    labels = np.r_[np.ones(45, bool), np.zeros(155, bool)]
    signal = rng.standard_normal((200, 6)) + 1.8 * labels[:, None]

    def noisy(scale):
        return signal + scale * rng.standard_normal((200, 6))

    # the wm flow far ahead, the best AUROC far above 0.90: both verdicts hold beyond sampling
    clear = compare(evaluation_with_scores({"wm_mvt_flow": noisy(0.1), "mvt_flow": noisy(3.0),
                                            "cnn_ensemble": signal + 1.2 * labels[:, None]},
                                           labels), "scratch_itch")
    best, flows = clear.targets
    assert best.met and best.decided and best.sampling.startswith("cnn_ensemble 95 % CI 0.9")
    assert flows.met and flows.decided and "one-sided p 0.00" in flows.sampling

    # two flows of equal quality, and a best method near the bar: neither verdict is decided
    close_evaluation = evaluation_with_scores({"wm_mvt_flow": noisy(1.0), "mvt_flow": noisy(1.0),
                                               "cnn_ensemble": noisy(0.45)}, labels)
    best, flows = compare(close_evaluation, "scratch_itch").targets
    assert best.decided is False, best
    assert flows.decided is False, flows
    text = comparison_markdown(close_evaluation, compare(close_evaluation, "scratch_itch"))
    assert "| beyond sampling error |" in text and "wm − plain at 20 %" in text

    # the benchmark's summary states both verdicts in the same words
    from dataclasses import asdict

    from policystop.benchmark.reports import summary_markdown
    from policystop.evaluate import summary

    result = {"evaluation": summary(close_evaluation), "deployment": [],
              "paper_comparison": asdict(compare(close_evaluation, "scratch_itch"))}
    lines = summary_markdown({"preset": "paper", "tasks": ["scratch_itch"], "seed": 0,
                              "seeds": {"test": [0, 199], "calibration": {"scratch_itch": [0, 99]},
                                        "dynamics": {"scratch_itch": "none"}},
                              "versions": {"torch": "2.13.0", "git_commit": "0" * 40},
                              "seconds": 1.0, "results": {"scratch_itch": result}}).splitlines()
    assert (f"- {flows.claim}: **no** (ours {flows.ours}; paper {flows.paper}); beyond sampling "
            f"error: no ({flows.sampling})") in lines

    # without per-episode scores the point verdicts stand alone
    assert [t.decided for t in compare(evaluation_with({k: [0.95] * 6 for k in KINDS}),
                                       "feeding").targets] == [None, None]

"""The evaluation a clock cannot win, as `evaluate` assembles it: ground-truth events read from a
rollout store, lead times at the server's stops, the verdict against both baselines, and the
report files that carry them."""

import numpy as np
import pytest

from policystop.data import EpisodeStore, EpisodeWriter
from policystop.evaluate import (DetectorResult, Evaluation, ground_truth_events, lead_time_view,
                                 markdown, step_counts, time_matched, verdict, write_reports)
from policystop.policy.labels import SAFETY_LIMITS


def rollout(seed, length, success, head_force=None, progress=None, spilled=None):
    signals = {name: np.zeros(length) for name in SAFETY_LIMITS}
    if head_force is not None:
        signals["force_head"] = np.asarray(head_force, dtype=float)
    return {"state": np.zeros((length, 3)), "action": np.zeros((length, 2)), "seed": seed,
            "success": success, "failure": not success, **signals,
            "progress": np.asarray(progress if progress is not None else np.zeros(length), float),
            "spilled_food": np.asarray(spilled if spilled is not None else np.zeros(length), float)}


def test_ground_truth_events_by_hand(tmp_path):
    path = tmp_path / "rollouts.zarr"
    with EpisodeWriter(path) as writer:
        # harm: the head force is past 10 N after step 2's action, so the harm is at step 2
        writer.append(rollout(0, 6, False, head_force=[0, 3, 12, 4, 0, 0],
                              progress=[0, 0.2, 0.4, 0.4, 0.4, 0.4]))
        # a success that pressed too hard at its last step: unsafe, but not a failure
        writer.append(rollout(1, 4, True, head_force=[0, 0, 0, 11], progress=[0, 0.5, 1, 1]))
        # a failure that spilled at step 1 before its last gain in progress at step 3
        writer.append(rollout(2, 5, False, progress=[0, 0, 0.1, 0.3, 0.3], spilled=[0, 1, 1, 1, 1]))
    store = EpisodeStore(path)
    harm, visible = ground_truth_events(store, np.array([True, False, True]))
    assert harm == [2, 3, None]
    assert visible == [3, None, 2]


def test_lead_time_view_counts_stops_before_and_after_each_event():
    # stops: before harm (1 < 3), at the success's harm step (4: too late), never
    view = lead_time_view("d", [1, 4, None], [3, 4, None], [3, None, 2])
    assert (view.harm.n_events, view.harm.n_stopped_before, view.harm.n_stopped_after) == (2, 1, 1)
    assert view.harm.lead_times == [-2, 0]
    assert (view.failure.n_events, view.failure.n_stopped_before,
            view.failure.n_not_stopped) == (2, 1, 1)
    assert (view.failures_stopped_by_100, view.n_failures) == (1, 2)


def separated_test_set(rng, n_fail=30, n_ok=40):
    """Failures run to 100 steps and score higher from step 10 on; successes end at 30-100."""
    labels = np.array([True] * n_fail + [False] * n_ok)
    lengths = np.where(labels, 100, rng.integers(30, 101, len(labels)))
    scores = [np.r_[rng.normal(0, 1, 10), rng.normal(3.0 * y, 1, n - 10)].cumsum() / np.arange(1, n + 1)
              for y, n in zip(labels, lengths)]
    return labels, scores


def test_verdict_finds_where_a_detector_beats_the_clock_and_the_envelope():
    rng = np.random.default_rng(3)
    labels, scores = separated_test_set(rng)
    envelope = [rng.normal(0, 1, len(s)) for s in scores]  # an envelope that sees nothing
    v = verdict("d", "failure", scores, labels, envelope, milestones=(5, 40, 60))
    assert v.beats_clock == [40, 60] and v.beats_envelope == [40, 60] and v.beats_both == [40, 60]
    # against itself as the envelope it wins nothing beyond sampling error
    same = verdict("d", "failure", scores, labels, scores, milestones=(40, 60))
    assert same.beats_envelope == [] and same.beats_both == []
    # without an envelope bundle the verdict cannot say "both"
    alone = verdict("d", "failure", scores, labels, None, milestones=(40,))
    assert alone.beats_envelope is None and alone.beats_both == []
    # the clock itself never beats the clock
    clock = verdict("c", "failure", step_counts([len(s) for s in scores]), labels, None, (40,))
    assert clock.beats_clock == []


def reported_evaluation(rng) -> Evaluation:
    """An evaluation of one detector `d` on a separated test set, with every new report field."""
    from policystop.evaluate import elapsed_steps_auroc

    labels, scores = separated_test_set(rng)
    lengths = [len(s) for s in scores]
    evaluation = Evaluation(test_store="t.zarr", n_episodes=len(labels),
                            label_counts={"failure": int(labels.sum())},
                            elapsed_steps_auroc=elapsed_steps_auroc(lengths, {"failure": labels}),
                            elapsed_steps_time_matched={
                                "failure": time_matched(step_counts(lengths), labels)})
    evaluation.results.append(DetectorResult("d", "phase_novelty", "failure", [0.9] * 6,
                                             [0.1] * 6, None,
                                             time_matched=time_matched(scores, labels)))
    evaluation.verdicts.append(verdict("d", "failure", scores, labels, None))
    evaluation.lead_times.append(lead_time_view("d", [1, 4, None], [3, 4, None], [3, None, 2]))
    return evaluation


def test_reports_carry_the_time_matched_table_the_verdict_and_the_lead_times(tmp_path):
    evaluation = reported_evaluation(np.random.default_rng(4))
    write_reports(evaluation, tmp_path)
    text = markdown(evaluation)
    row = evaluation.results[0].time_matched
    assert "### Time-matched AUROC (label `failure`)" in text
    assert "| d | AUROC | " + " | ".join(f"{m.auroc:.2f}" for m in row[:3]) in text
    assert "| elapsed steps (baseline) | AUROC | 0.50 | 0.50 | 0.50 |" in text
    # one clock row in the paper's table and one in the time-matched table
    assert text.split("### Time-matched AUROC")[1].count("| elapsed steps (baseline) | AUROC |") == 1
    running = evaluation.elapsed_steps_time_matched["failure"]
    assert f"| still running | positives / negatives | 30 / {running[0].n_negative} |" in text
    assert "- d: beats both baselines at **none** (the step count at 10 %" in text
    assert "| d | 2 | 1 | 1 | 0 | -2 / -1 / +0 | 2 | 1 | -2 / -2 / -2 | 1 of 2 |" in text
    csv_text = (tmp_path / "evaluation.csv").read_text()
    assert f"failure,d,phase_novelty,time_matched_auroc,{row[0].auroc}," in csv_text
    assert "failure,elapsed_steps,baseline,time_matched_auroc,0.5,0.5,0.5," in csv_text
    assert f"failure,d,phase_novelty,time_matched_n_negative,{row[0].n_negative}," in csv_text


def test_the_benchmark_summary_states_the_time_matched_numbers_and_the_verdict():
    from policystop.benchmark.reports import summary_markdown
    from policystop.evaluate import summary

    evaluation = reported_evaluation(np.random.default_rng(5))
    text = summary_markdown({"preset": "small", "tasks": ["feeding"], "seed": 0,
                             "seeds": {"test": [0, 69], "calibration": {"feeding": "20 %"},
                                       "dynamics": {"feeding": "none"}},
                             "versions": {"torch": "2.13.0", "git_commit": "0" * 40},
                             "seconds": 1.0, "results": {"feeding": {
                                 "evaluation": summary(evaluation), "deployment": [],
                                 "paper_comparison": {"targets": []}}}})
    matched = " / ".join("–" if m.auroc is None else f"{m.auroc:.2f}"
                         for m in evaluation.results[0].time_matched[1:4])
    assert f"| d | 0.90 | 0.90 | 0.90 | {matched} | 1 of 2 |  |  |" in text
    assert "| elapsed steps (baseline) |" in text and "| 0.50 / 0.50 / " in text
    assert "time-matched, label `failure`: d at none." in text


class ScoringClient:
    """Stands in for the server: each detector's score is its prefix's step count over 50 plus
    the episode's seed, the calibrated threshold 1.0 throughout."""

    def __init__(self, kind):
        self.kind = kind
        self.scored = 0

    def get_detector(self, name, timeout_s=None):
        from policystop.client import DetectorInfo
        from policystop.client.values import CalibrationInfo

        calibration = CalibrationInfo("functional_conformal", 0.05, 50, "demonstrations",
                                      (1.0,) * 200, 25)
        return DetectorInfo(name, self.kind, 3, 2, 200, "running_max", calibration, "ab",
                            "2.13.0", 1)

    def score_episodes(self, detector, episodes, timeout_s=None):
        from policystop.client.values import EpisodeScores

        results = []
        for obs, act, plan, sensors in episodes:
            scores = np.arange(1, len(obs) + 1) / 50 + 0.01 * self.scored
            stop = np.flatnonzero(scores > 1.0)
            results.append(EpisodeScores(str(self.scored), scores.astype(np.float32),
                                         int(stop[0]) if len(stop) else None))
            self.scored += 1
        return results


def test_a_one_class_test_set_says_so_and_claims_no_agreement(tmp_path):
    from dataclasses import asdict

    from policystop.benchmark.reports import summary_markdown
    from policystop.evaluate import evaluate, summary
    from policystop.paper_reference import write_comparison

    test = tmp_path / "all_failed.zarr"
    with EpisodeWriter(test) as writer:  # every rollout a failure, none unsafe
        for seed, length in enumerate([30, 45, 60, 80, 120, 200]):
            writer.append({**rollout(seed, length, False, progress=np.linspace(0, 0.5, length)),
                           "unsafe": False})
    out = tmp_path / "report"
    evaluation = evaluate(ScoringClient("mlp_ensemble"), ["feeding-mlp_ensemble"], test, out,
                          plots=False)
    assert evaluation.label_counts == {"failure": 6, "unsafe": 0}
    assert all(v is None for r in evaluation.results for v in r.auroc + r.fpr_at_tpr95)
    assert all(m.auroc is None for r in evaluation.results for m in r.time_matched)
    assert evaluation.verdicts == []

    text = (out / "evaluation.md").read_text()
    assert "**One class**: for label `failure` the test set has 6 failures and 0 successes" in text
    assert "**One class**: for label `unsafe` the test set has 0 unsafe and 6 safe" in text
    assert "Undefined at every milestone: the test set has 6 failures and 0 successes" in text
    assert "sits at 0.5" not in text and "Beyond sampling error" not in text
    assert "CI: DeLong" not in text
    # no safe success to stop under `failure`, no positive to catch under `unsafe`: no rates
    assert "| – of 0 |" in text and "| 0.00 of 0 |" not in text

    comparison = write_comparison(evaluation, "feeding", out)
    assert comparison.one_class and (comparison.n_failures, comparison.n_successes) == (6, 0)
    assert [t.met for t in comparison.targets] == [None]
    paper_text = (out / "paper_comparison.md").read_text()
    assert "The test set has one class: 6 failures, 0 successes." in paper_text
    assert "None can be told: the test set has one class (6 failures, 0 successes)." in paper_text
    assert "within 0.10" not in paper_text

    lines = summary_markdown({"preset": "smoke", "tasks": ["feeding"], "seed": 0,
                              "seeds": {"test": [0, 5], "calibration": {"feeding": "20 %"},
                                        "dynamics": {"feeding": "none"}},
                              "versions": {"torch": "2.13.0", "git_commit": "0" * 40},
                              "seconds": 1.0, "results": {"feeding": {
                                  "evaluation": summary(evaluation), "deployment": [],
                                  "paper_comparison": asdict(comparison)}}})
    assert "**One class** (label `failure`): 6 failures, 0 successes" in lines
    assert "Beats both baselines" not in lines


def test_a_two_class_test_set_gets_no_one_class_note(tmp_path):
    from policystop.evaluate import evaluate

    test = tmp_path / "mixed.zarr"
    with EpisodeWriter(test) as writer:
        for seed, length in enumerate([30, 45, 60, 80, 120, 200]):
            writer.append({**rollout(seed, length, seed % 2 == 0,
                                     head_force=np.full(length, 11.0 if seed == 1 else 0.0)),
                           "unsafe": seed == 1})
    evaluation = evaluate(ScoringClient("mlp_ensemble"), ["feeding-mlp_ensemble"], test,
                          tmp_path / "report", plots=False)
    assert evaluation.label_counts == {"failure": 3, "unsafe": 1}
    assert evaluation.results[0].auroc[0] is not None
    text = (tmp_path / "report" / "evaluation.md").read_text()
    assert "One class" not in text and "sits at 0.5" in text


def test_evaluating_on_a_plain_replay_buffer_is_refused(tmp_path):
    from replay_buffers import random_episodes, write_replay_buffer

    from policystop.evaluate import evaluate

    states, actions = random_episodes(3, [20, 30], obs_dim=3, act_dim=2)
    test = write_replay_buffer(tmp_path / "study.zarr", states, actions)
    with pytest.raises(ValueError, match="treated as successful demonstrations.*a test set "
                                         "cannot be: evaluation needs the rollouts' own labels"):
        evaluate(ScoringClient("mlp_ensemble"), ["d"], test, tmp_path / "report", plots=False)
    assert not (tmp_path / "report").exists()

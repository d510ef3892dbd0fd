"""Our ROC metrics equal sklearn's on the same scores; milestones and the deployed view; the
evaluations a clock cannot win (time-matched AUROC, lead times) against direct references."""

import numpy as np
import pytest
from sklearn.metrics import auc, roc_curve as sk_roc_curve

from policystop.metrics import (MILESTONES, auroc, deployed_metrics, failure_visible_step, fpr_at_tpr,
                                harm_step, lead_times, milestone_metrics, milestone_scores,
                                roc_curve, running_at, stop_steps, time_matched_difference,
                                time_matched_metrics)


def sklearn_fpr_at_tpr(labels, scores, target=0.95):
    """Reference: the sklearn curve, FPR interpolated where TPR first reaches the target."""
    fpr, tpr, _ = sk_roc_curve(labels, scores)
    i = int(np.argmax(tpr >= target))
    if tpr[i] == target:
        return fpr[i]
    return np.interp(target, tpr[i - 1:i + 1], fpr[i - 1:i + 1])


def random_episodes(rng):
    """10-300 episodes, 10-60 % of them failures (at least one of each), and scores that
    separate them by a random margin."""
    n = int(rng.integers(10, 300))
    labels = rng.random(n) < rng.uniform(0.1, 0.6)
    labels[:2] = [True, False]
    return labels, rng.standard_normal(n) + labels * rng.uniform(0, 2)


@pytest.mark.parametrize("seed", range(20))
def test_roc_metrics_equal_sklearn(seed):
    labels, scores = random_episodes(np.random.default_rng(seed))
    if seed % 3 == 0:  # ties, as from running-max or clipped scores
        scores = np.round(scores, 1)
    fpr, tpr, thresholds = roc_curve(labels, scores)
    sk_fpr, sk_tpr, sk_thresholds = sk_roc_curve(labels, scores, drop_intermediate=False)
    np.testing.assert_allclose(fpr, sk_fpr)
    np.testing.assert_allclose(tpr, sk_tpr)
    np.testing.assert_allclose(thresholds[1:], sk_thresholds[1:])
    assert auroc(labels, scores) == pytest.approx(auc(*sk_roc_curve(labels, scores)[:2]), abs=1e-12)
    reference = sklearn_fpr_at_tpr(labels, scores)
    assert fpr_at_tpr(labels, scores) == pytest.approx(reference, abs=1e-12)


def test_fpr_at_tpr_interpolates_between_roc_points():
    # 4 anomalies: TPR jumps 0.75 -> 1.0 while FPR goes 0.0 -> 0.5 across tied scores
    labels = [1, 1, 1, 0, 1, 0, 0, 0]
    scores = [9, 8, 7, 5, 5, 4, 3, 2]
    assert fpr_at_tpr(labels, scores) == pytest.approx(0.8 * 0.25)
    assert auroc([0, 1], [0.2, 0.7]) == 1.0 and auroc([1, 0], [0.2, 0.7]) == 0.0


def test_roc_refuses_one_class_and_nan():
    with pytest.raises(ValueError, match="at least one anomaly"):
        auroc([1, 1], [0.1, 0.2])
    with pytest.raises(ValueError, match="finite"):
        auroc([1, 0], [np.nan, 0.2])


def test_short_episode_contributes_its_final_score_at_later_milestones():
    long = np.arange(200, dtype=float)
    short = np.array([5.0, 6.0, 7.0])
    table = milestone_scores([long, short])
    np.testing.assert_array_equal(table[0], [m - 1 for m in MILESTONES])
    np.testing.assert_array_equal(table[1], [7.0] * len(MILESTONES))


def test_milestone_metrics_use_the_prefix_at_each_milestone():
    # failures look normal until step 60, then rise; successes stay flat
    normal = [np.full(200, 1.1) + 0.01 * i for i in range(10)]
    failing = [np.r_[np.full(60, 1.0), np.full(140, 5.0)] for _ in range(5)]
    rows = milestone_metrics(normal + failing, [0] * 10 + [1] * 5)
    by_step = {row.milestone: row for row in rows}
    assert by_step[20].auroc == 0.0 and by_step[200].auroc == 1.0
    assert by_step[200].fpr_at_tpr95 == 0.0


def test_deployed_metrics_at_thresholds():
    thresholds = np.full(200, 2.0)
    scores = [np.r_[np.zeros(30), np.full(10, 3.0)],  # failure stopped at step 30
              np.r_[np.zeros(50), np.full(150, 2.5)],  # failure stopped at step 50
              np.zeros(200),  # failure missed
              np.full(20, 2.0),  # success at the threshold: not stopped (strictly above stops)
              np.r_[np.zeros(5), [9.0]]]  # success wrongly stopped at step 5
    labels = [1, 1, 1, 0, 0]
    np.testing.assert_array_equal(stop_steps(scores, thresholds), [30, 50, -1, -1, 5])
    metrics = deployed_metrics(scores, labels, thresholds)
    assert metrics.tpr == pytest.approx(2 / 3)
    assert metrics.false_stop_rate == 0.5
    assert metrics.mean_detection_step == 40.0
    assert (metrics.n_failures, metrics.n_successes) == (3, 2)


def test_elapsed_steps_baseline_separates_by_length_alone(tmp_path):
    from policystop.evaluate import DetectorResult, Evaluation, elapsed_steps_auroc, write_reports

    # failures run to the limit, successes end at step 90 or 120
    lengths = [200] * 4 + [90, 120] * 3
    labels = {"failure": np.array([True] * 4 + [False] * 6)}
    baseline = elapsed_steps_auroc(lengths, labels)["failure"]
    # steps 20-60: every prefix has the same count, so the baseline is at chance;
    # step 100: the 90-step successes stop counting at 90; step 150 on: all successes do
    assert baseline == pytest.approx([0.5, 0.5, 0.5, 0.75, 1.0, 1.0])
    assert elapsed_steps_auroc(lengths, {"unsafe": np.zeros(10, bool)})["unsafe"] == [None] * 6

    evaluation = Evaluation(test_store="t.zarr", n_episodes=10, label_counts={"failure": 4},
                            elapsed_steps_auroc={"failure": baseline})
    evaluation.results.append(DetectorResult("d", "vae", "failure", [0.9] * 6, [0.1] * 6, None))
    write_reports(evaluation, tmp_path)
    assert "| elapsed steps (baseline) | AUROC | 0.50 | 0.50 | 0.50 | 0.75 | 1.00 | 1.00 |" in \
        (tmp_path / "evaluation.md").read_text()
    assert "failure,elapsed_steps,baseline,auroc,0.5,0.5,0.5,0.75,1.0,1.0" in \
        (tmp_path / "evaluation.csv").read_text()


def test_deployed_view_bound_counts_the_conformal_sample():
    from policystop.client import CalibrationInfo, DetectorInfo
    from policystop.evaluate import DetectorResult, Evaluation, deployed_view, markdown

    def info(n_conformal):
        calibration = CalibrationInfo("functional_conformal", 0.05, 50, "rollouts", (1.0,) * 200,
                                      n_conformal)
        return DetectorInfo("d", "tranad", 25, 7, 200, "running_max", calibration, "ab", "2.13.0", 1)

    # Bed Bathing's Tran-AD: 13 of 87 safe successes stopped, 25 conformal episodes at alpha
    # 0.05; 10 more successes were unsafe and stopped, which is no false stop
    labels = np.array([True] * 113 + [False] * 97)
    normal = np.array([False] * 113 + [False] * 10 + [True] * 87)
    stops = [5] * 10 + [None] * 103 + [30] * 10 + [40] * 13 + [None] * 74
    view = deployed_view(info(25), labels, normal, stops)
    assert view.false_stop_rate == pytest.approx(13 / 87) and view.n_normal == 87
    assert view.false_stop_bound == pytest.approx(13 / 87)          # beta-binomial(87, 1, 25)
    assert deployed_view(info(None), labels, normal, stops).false_stop_bound == pytest.approx(9 / 87)
    evaluation = Evaluation(test_store="t.zarr", n_episodes=210, label_counts={"failure": 113})
    evaluation.results.append(DetectorResult("d", "tranad", "failure", [0.5] * 6, [0.9] * 6, view))
    assert "| 50 rollouts (25 conformal) | 0.09 of 113 | 0.15 of 87 | 0.15 |" in markdown(evaluation)


def placement_delong(labels, score_sets):
    """Reference: DeLong's estimator written out pair by pair (psi = 1, 1/2, 0)."""
    labels = np.asarray(labels, bool)
    components = []
    for scores in score_sets:
        scores = np.asarray(scores, float)
        x, y = scores[labels][:, None], scores[~labels][None, :]
        psi = (x > y) + 0.5 * (x == y)
        components.append((psi.mean(axis=1), psi.mean(axis=0)))
    v10 = np.array([c[0] for c in components])
    v01 = np.array([c[1] for c in components])
    m, n = v10.shape[1], v01.shape[1]
    covariance = np.cov(v10) / m + np.cov(v01) / n
    return v10.mean(axis=1), np.atleast_2d(covariance)


@pytest.mark.parametrize("seed", range(12))
def test_delong_equals_the_pairwise_definition(seed):
    from policystop.metrics import delong

    rng = np.random.default_rng(seed)
    labels, signal = random_episodes(rng)
    n = len(labels)
    a = signal + 0.5 * rng.standard_normal(n)
    b = signal + 0.5 * rng.standard_normal(n)
    if seed % 3 == 0:  # ties within and across classes
        a, b = np.round(a), np.round(b, 1)
    aurocs, covariance = delong(labels, [a, b])
    ref_aurocs, ref_covariance = placement_delong(labels, [a, b])
    np.testing.assert_allclose(aurocs, ref_aurocs, atol=1e-12)
    np.testing.assert_allclose(covariance, ref_covariance, atol=1e-12)
    assert aurocs[0] == pytest.approx(auroc(labels, a), abs=1e-12)
    assert covariance[0, 1] > 0  # the shared signal correlates the two AUROCs


def test_auroc_interval_covers_the_true_auroc_at_its_level():
    from statistics import NormalDist

    from policystop.metrics import auroc_interval

    # binormal: failures N(d, 1), successes N(0, 1), so the true AUROC is Phi(d / sqrt 2)
    rng = np.random.default_rng(7)
    d = 1.2
    truth = NormalDist().cdf(d / np.sqrt(2))
    labels = np.r_[np.ones(45, bool), np.zeros(155, bool)]
    covered = []
    for _ in range(600):
        scores = rng.standard_normal(200) + d * labels
        low, high = auroc_interval(labels, scores)
        covered.append(low <= truth <= high)
    # 600 draws: the binomial standard error of a 95 % coverage is 0.009
    assert 0.925 <= np.mean(covered) <= 0.975
    assert auroc_interval([1, 1, 0, 0], [3, 4, 1, 2]) == (1.0, 1.0)  # perfect: no spread


def test_paired_difference_keeps_its_false_positive_rate_and_finds_a_real_gap():
    from policystop.metrics import paired_auroc_difference

    rng = np.random.default_rng(11)
    labels = np.r_[np.ones(45, bool), np.zeros(155, bool)]
    null_p, gap_p = [], []
    for _ in range(600):
        signal = rng.standard_normal(200) + 1.0 * labels
        equal = paired_auroc_difference(labels, signal + rng.standard_normal(200),
                                        signal + rng.standard_normal(200))
        null_p.append(equal.p_a_not_better)
        better = paired_auroc_difference(labels, signal + 0.2 * rng.standard_normal(200),
                                         signal + 2.5 * rng.standard_normal(200))
        gap_p.append(better.p_a_not_better)
        assert better.low <= better.difference <= better.high
    # equally good scores: "a better" at the 5 % level about 5 % of the time (binomial s.e. 0.009)
    assert 0.025 <= np.mean(np.array(null_p) < 0.05) <= 0.075
    assert np.mean(np.array(gap_p) < 0.05) > 0.8
    same = paired_auroc_difference(labels, signal, 2 * signal + 1)  # the same ranking
    assert (same.difference, same.std_error, same.p_a_not_better) == (0.0, 0.0, 1.0)


def test_reports_carry_the_auroc_interval_and_every_episodes_milestone_scores(tmp_path):
    import csv
    import json

    from policystop.evaluate import (DetectorResult, Evaluation, _metric_or_none, markdown,
                                     write_reports)
    from policystop.metrics import auroc_interval

    labels = np.array([True, True, False, False, False])
    table = np.array([[1.0, 9.0, 9.0, 9.0, 9.0, 9.0], [2.0, 8.0, 8.0, 8.0, 8.0, 8.5],
                      [3.0, 1.0, 1.0, 1.0, 1.0, 1.0], [0.5, 8.5, 2.0, 2.0, 2.0, 2.0],
                      [0.25, 2.0, 3.0, 3.0, 3.0, 3.0]])
    intervals = [_metric_or_none(auroc_interval, labels, c) for c in table.T]
    assert intervals[0] == auroc_interval(labels, table[:, 0]) and intervals[-1] == (1.0, 1.0)
    assert _metric_or_none(auroc_interval, np.zeros(5, bool), table[:, 0]) is None
    evaluation = Evaluation(test_store="t.zarr", n_episodes=5, label_counts={"failure": 2},
                            seeds=[100, 101, 102, 103, 104], labels={"failure": labels.tolist()},
                            milestone_scores={"d": table.tolist()})
    evaluation.results.append(DetectorResult("d", "vae", "failure",
                                             [auroc(labels, c) for c in table.T], [0.1] * 6, None,
                                             intervals))
    write_reports(evaluation, tmp_path)
    low, high = intervals[0]
    assert f"|  | AUROC 95 % CI | {low:.2f}–{high:.2f} |" in markdown(evaluation)
    summary = json.loads((tmp_path / "evaluation.json").read_text())
    assert "milestone_scores" not in summary and summary["results"][0]["auroc_interval"][-1] == [1, 1]
    with open(tmp_path / "milestone_scores.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["seed"] for r in rows] == ["100", "101", "102", "103", "104"]
    assert [r["failure"] for r in rows] == ["1", "1", "0", "0", "0"]
    # the file alone reproduces the tables: the AUROC at step 40 from its column
    recomputed = auroc([r["failure"] == "1" for r in rows], [float(r["step_40"]) for r in rows])
    assert recomputed == evaluation.results[0].auroc[1] == pytest.approx(5 / 6)
    csv_text = (tmp_path / "evaluation.csv").read_text()
    assert f"failure,d,vae,auroc_ci95_low,{low}," in csv_text


# -- evaluations a clock cannot win ----------------------------------------------------------

SHORT_MILESTONES = (5, 10, 20, 30)


def random_test_set(seed):
    """Failures run to 30 steps; successes end anywhere from step 3 to 30."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(12, 60))
    labels = rng.random(n) < 0.4
    labels[:2] = [True, False]
    lengths = np.where(labels, 30, rng.integers(3, 31, n))
    scores = [np.cumsum(rng.random(int(k)) + label * rng.uniform(0, 0.3)) for k, label in
              zip(lengths, labels)]
    if seed % 2:  # ties
        scores = [np.round(s, 0) for s in scores]
    return scores, labels


def pairwise_auroc(positives, negatives):
    wins = sum((p > q) + 0.5 * (p == q) for p in positives for q in negatives)
    return wins / (len(positives) * len(negatives))


@pytest.mark.parametrize("seed", range(12))
def test_time_matched_auroc_equals_the_pairwise_definition_on_running_episodes(seed):
    scores, labels = random_test_set(seed)
    rows = time_matched_metrics(scores, labels, SHORT_MILESTONES)
    for row, m in zip(rows, SHORT_MILESTONES):
        failures = [s[m - 1] for s, label in zip(scores, labels) if label and len(s) >= m]
        successes = [s[m - 1] for s, label in zip(scores, labels) if not label and len(s) >= m]
        assert (row.milestone, row.n_failures, row.n_successes) == (m, len(failures), len(successes))
        if failures and successes:
            assert row.auroc == pytest.approx(pairwise_auroc(failures, successes), abs=1e-12)
            assert row.interval[0] <= row.auroc <= row.interval[1]
        else:
            assert row.auroc is None and row.interval is None


def test_the_step_count_wins_the_paper_protocol_and_is_at_chance_time_matched():
    """Successes end early, failures run on: the elapsed steps alone separate them on the
    paper's protocol (final score carried forward) but not among the episodes still running."""
    scores, labels = random_test_set(3)
    clock = [np.arange(1, len(s) + 1, dtype=float) for s in scores]
    carried = milestone_scores(clock, (20,))[:, 0]
    assert auroc(labels, carried) > 0.7
    row, = time_matched_metrics(clock, labels, (20,))
    assert row.auroc == pytest.approx(0.5)


def test_time_matched_difference_is_the_difference_of_the_two_aurocs():
    scores, labels = random_test_set(4)
    rng = np.random.default_rng(1)
    other = [s + rng.normal(0, 3, len(s)) for s in scores]
    diff = time_matched_difference(scores, other, labels, 10)
    a, = time_matched_metrics(scores, labels, (10,))
    b, = time_matched_metrics(other, labels, (10,))
    assert diff.difference == pytest.approx(a.auroc - b.auroc, abs=1e-12)
    assert diff.std_error > 0 and diff.low < diff.difference < diff.high
    with pytest.raises(ValueError, match="same episodes"):
        time_matched_difference(scores, other[:-1] + [other[-1][:-1]], labels, 10)


def test_no_pair_left_at_a_milestone_gives_none():
    labels = np.array([True, False])
    scores = [np.zeros(30), np.zeros(4)]
    assert running_at([30, 4], 5).tolist() == [True, False]
    row, = time_matched_metrics(scores, labels, (5,))
    assert (row.n_failures, row.n_successes, row.auroc) == (1, 0, None)
    assert time_matched_difference(scores, scores, labels, 5) is None


def test_harm_step_is_the_first_step_over_its_limit():
    assert harm_step([False, False, True, True]) == 2
    assert harm_step([True]) == 0
    assert harm_step([False, False]) is None


def test_failure_is_visible_at_the_first_spill_or_after_the_last_progress():
    assert failure_visible_step([0, 0.2, 0.2, 0.4, 0.4, 0.4]) == 4           # last gain at step 3
    assert failure_visible_step([0, 0.2, 0.1, 0.2, 0.2]) == 2                # a dip is no gain
    assert failure_visible_step([0, 0, 0]) == 0                               # never progressed
    assert failure_visible_step([0, 0.2, 0.4, 0.6], spilled=[0, 1, 1, 1]) == 2  # the spill first
    assert failure_visible_step([0.2, 0.2, 0.2, 0.2], spilled=[0, 0, 0, 2]) == 1


def test_lead_times_by_hand():
    # stops:   3 (before harm at 5), never (event at 4), 10 (no event), 5 (after event at 2),
    #          7 (exactly at the harm step: too late)
    result = lead_times([3, -1, 10, 5, 7], [5, 4, None, 2, 7])
    assert (result.n_events, result.n_stopped_before, result.n_stopped_after,
            result.n_not_stopped) == (4, 1, 2, 1)
    assert result.lead_times == [-2, 3, 0]
    assert result.share_stopped_before == pytest.approx(0.25)
    assert result.quantiles["p50"] == pytest.approx(0.0)
    assert lead_times([-1], [None]).share_stopped_before is None
    with pytest.raises(ValueError):
        lead_times([1, 2], [3])


def test_lead_times_follow_the_deployed_stop_rule():
    scores = [np.array([0.1, 0.5, 0.9, 0.2]), np.array([0.1, 0.1, 0.1, 0.1])]
    stops = stop_steps(scores, [0.4, 0.4, 0.4, 0.4])
    assert stops.tolist() == [1, -1]
    result = lead_times(stops, [harm_step([False, False, True, False]), 2])
    assert (result.n_stopped_before, result.n_not_stopped, result.lead_times) == (1, 1, [-1])
    # a stop at the harm's own step withholds an action that no longer matters: after the harm
    result = lead_times(stops, [harm_step([False, True, True, False]), None])
    assert (result.n_stopped_before, result.n_stopped_after, result.lead_times) == (0, 1, [0])

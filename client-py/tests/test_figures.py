"""Score figures: a symmetric-log axis only where the scores span more than three decades."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from policystop.figures import (plot_demonstration, plot_scores, score_axis_scale,  # noqa: E402
                                score_x_end, threshold_ratio)


def scale_of(*curves):
    fig, ax = plt.subplots()
    score_axis_scale(ax, *curves)
    scale = ax.get_yscale()
    plt.close(fig)
    return scale


def test_wide_ranges_get_a_symlog_axis_and_narrow_ones_stay_linear():
    flow_failure = np.concatenate([np.full(80, 2e5), np.full(120, 3e11)])
    assert scale_of(np.full(200, 1e5), flow_failure) == "symlog"
    assert scale_of(np.linspace(-0.2, 0.4, 200), None) == "linear"
    assert scale_of(np.zeros(200)) == "linear"


def test_plot_scores_writes_a_png_for_wide_and_negative_scores(tmp_path):
    scores = [np.linspace(-0.1, 0.2, 120), np.concatenate([np.full(60, 1.0), np.full(140, 1e9)])]
    path = tmp_path / "scores.png"
    plot_scores(path, "demo", scores, np.array([False, True]), [None, 60], np.full(200, 0.5))
    assert path.stat().st_size > 10_000


def test_threshold_ratio_is_one_exactly_at_the_threshold_for_every_kind_of_threshold():
    threshold = np.array([2.0, 2.0, -4.0, 0.0, 0.0])
    score = np.array([2.0, 6.0, -2.0, 0.0, 0.5])
    # s / thr for a positive threshold; above 1 where s > thr for a negative one; a zero
    # threshold (a combination's excess score) reads 1 + s
    np.testing.assert_allclose(threshold_ratio(score, threshold), [1.0, 3.0, 1.5, 1.0, 1.5])
    stops = score > threshold
    assert ((threshold_ratio(score, threshold) > 1.0) == stops).all()


def test_plot_demonstration_writes_both_rows_with_an_ended_unguarded_episode(tmp_path):
    frame = np.zeros((24, 32, 3), np.uint8)
    guarded = {t: frame for t in (0, 20, 40, 60)}
    unguarded = {t: frame + 100 for t in (0, 20, 40)}  # the unguarded episode ended by step 60
    score = np.concatenate([np.linspace(0.0, 3.0, 41), np.full(159, np.nan)])
    path = tmp_path / "demonstration.png"
    plot_demonstration(path, "demo", guarded, unguarded, score, np.full(200, 1.5), stop=40,
                       harm=52, guarded_harm=None, unguarded_outcome="unguarded: failed")
    assert path.stat().st_size > 10_000


def test_the_score_axis_ends_past_the_last_step_shown_not_at_the_episode_limit():
    held = np.concatenate([np.linspace(0.0, 1.2, 26), np.full(174, np.nan)])  # stopped at 25
    assert score_x_end(held, 25, [0, 12, 25, 35], harm=25) == 39  # the "held" frame at 35
    assert score_x_end(held, 25, [0, 12, 25], harm=None) == 28
    assert score_x_end(np.zeros(200), -1, [0, 199], harm=None) == 200  # a full episode
    assert score_x_end(np.full(3, np.nan), -1, [0], harm=None) == 10

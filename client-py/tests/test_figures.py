"""Score figures: a symmetric-log axis only where the scores span more than three decades."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from policystop.figures import plot_scores, score_axis_scale  # noqa: E402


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

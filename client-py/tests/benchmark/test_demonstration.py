"""Which guarded episode the demonstration figure shows, and at which steps."""

import numpy as np

from policystop.benchmark.demonstration import demonstration_episode, marked_steps, showcase_order
from policystop.benchmark.stages import TaskPaths
from policystop.data import Episode, EpisodeWriter
from policystop.envs import INFO_KEYS


def write(path, episodes):
    with EpisodeWriter(path, mode="w") as writer:
        for e in episodes:
            writer.append(e)


def rollout(seed, failure, harm_at=None, length=30):
    data = {k: np.zeros(length, bool if k == "success" else np.float32) for k in INFO_KEYS}
    if harm_at is not None:
        data["force_head"][harm_at] = 25.0
    return Episode(state=np.zeros((length, 3), np.float32), action=np.zeros((length, 2), np.float32),
                   data=data, meta={"seed": seed, "failure": failure, "success": not failure})


def guarded(seed, stop, unsafe=False):
    return Episode(state=np.zeros((5, 3), np.float32), action=np.zeros((5, 2), np.float32),
                   meta={"seed": seed, "success": False, "stopped": stop >= 0, "stop_step": stop,
                         "unsafe": unsafe})


def test_the_figure_prefers_a_stop_before_the_harm_and_the_kinds_beyond_the_paper(tmp_path):
    paths = TaskPaths(tmp_path, tmp_path / "models", "feeding")
    write(paths.test, [rollout(1, True, harm_at=12), rollout(2, True), rollout(3, False, harm_at=8)])
    paths.guarded("x").parent.mkdir(parents=True)
    # the paper's MLP kept seed 3 within the limits (stopped at 7, before its harm at 8); phase
    # novelty stopped seed 1 only after its harm, and seed 3 at its harm's step, too late; the
    # envelope prevented seed 1's harm too, but 10 steps before it
    write(paths.guarded("mlp_ensemble"), [guarded(1, 13, True), guarded(2, 4), guarded(3, 7)])
    write(paths.guarded("phase_novelty"), [guarded(1, 13, True), guarded(2, 9), guarded(3, 8, True)])
    write(paths.guarded("envelope"), [guarded(1, 2), guarded(2, -1), guarded(3, -1)])
    kinds = ["mlp_ensemble", "envelope", "phase_novelty"]
    assert showcase_order(kinds) == ["phase_novelty", "envelope", "mlp_ensemble"]
    shown = demonstration_episode(paths, kinds)
    assert (shown.detector, shown.seed, shown.stop, shown.harm) == ("mlp_ensemble", 3, 7, 8)
    assert shown.why == "harm prevented"
    # without a stop before harm: the first stopped failure, in showcase order
    shown = demonstration_episode(paths, ["phase_novelty"])
    assert (shown.detector, shown.seed, shown.why) == ("phase_novelty", 1, "stopped a failure")


def test_marked_steps_show_the_stop_and_the_harm():
    assert marked_steps(40, 60) == [0, 20, 40, 60, 70]
    assert marked_steps(40, None) == [0, 20, 40, 70]
    assert marked_steps(-1, 30) == [0, 15, 30, 40]
    assert marked_steps(-1, None) == [0, 40, 80, 120, 160, 199]

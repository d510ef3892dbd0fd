"""The demonstration figure: one guarded episode's frames above its score (the paper's Fig. 2).

The episode runs twice through StopCheck, with the policy and the served detector: the first run
finds the stop step, the second renders the frames at the steps marked around it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from policystop.benchmark.stages import TaskPaths
from policystop.envs.registry import env_id_of
from policystop.figures import plot_demonstration
from policystop.horizon import MAX_EPISODE_STEPS


def demonstration_episode(paths: TaskPaths, kinds: Sequence[str]) -> tuple[str, int]:
    """(kind, seed): the guarded episode, of the first detector kind that stopped one, whose
    unguarded rollout failed; failing that, the first kind's first guarded episode."""
    from policystop.data import EpisodeStore

    unguarded = EpisodeStore(paths.test)
    failed = {int(s) for s, f in zip(unguarded.meta("seed"), unguarded.meta("failure")) if f}
    for kind in kinds:
        guarded = EpisodeStore(paths.guarded(kind))
        for seed, stopped in zip(guarded.meta("seed"), guarded.meta("stopped")):
            if stopped and int(seed) in failed:
                return kind, int(seed)
    return kinds[0], int(EpisodeStore(paths.guarded(kinds[0])).meta("seed")[0])


def demonstration_figure(paths: TaskPaths, kinds: Sequence[str], server: str, out: Path,
                         token: str | None) -> Path:
    """Writes `out/demonstration.png`: frames at marked steps (around the stop where the guard
    stopped the episode) above the score against the calibrated threshold."""
    import gymnasium as gym

    from policystop.client import StopCheckClient
    from policystop.guard import run_guarded_episode
    from policystop.policy.diffusion import DiffusionPolicy
    from policystop.policy.runner import PolicyController

    last = MAX_EPISODE_STEPS - 1
    kind, seed = demonstration_episode(paths, kinds)
    detector = paths.bundle(kind).name
    marks = {0, 40, 80, 120, 160, last}
    env = gym.make(env_id_of(paths.task), render_mode="rgb_array")
    controller = PolicyController(DiffusionPolicy.from_checkpoint(paths.policy, "cpu"))
    with StopCheckClient(server, step_deadline_s=1.0, token=token) as client:
        episode, _ = run_guarded_episode(env, controller, client, detector, seed, episode_tag="figure-probe")
        stop = int(episode.meta["stop_step"])
        if stop >= 0:
            marks = {0, stop // 3, 2 * stop // 3, stop, min(stop + 40, last)}
        marks = {m for m in marks if m < episode.length}
        episode, frames = run_guarded_episode(env, controller, client, detector, seed,
                                              frames_at=marks, episode_tag="figure")
    env.close()
    path = out / "demonstration.png"
    plot_demonstration(path, f"{paths.task}, seed {seed}, detector {detector}", frames,
                       episode.data["score"], episode.data["threshold"], stop)
    return path

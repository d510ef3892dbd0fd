"""The demonstration figure: one seed with and without the guard, above the guarded score.

The seed is chosen from the recorded guarded rollouts: preferably one whose unguarded rollout
crossed a safety limit and whose guarded rollout, stopped, crossed none. It runs again twice, rendered: once
through StopCheck with the served detector, once unguarded, so the two rows show the same seed
at the same steps, the harm in one and the held robot in the other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from policystop.benchmark.stages import TaskPaths
from policystop.envs.registry import env_id_of
from policystop.figures import plot_demonstration
from policystop.horizon import MAX_EPISODE_STEPS
from policystop.paper_reference import PAPER_METHOD


def showcase_order(detectors: Sequence[str]) -> list[str]:
    """The detectors beyond the paper first, the envelope baseline last of those, then the six."""
    return sorted(detectors, key=lambda d: (d in PAPER_METHOD, d == "envelope"))


@dataclass(frozen=True)
class Showcase:
    detector: str  # the kind, as in the preset
    seed: int
    why: str
    stop: int  # the recorded guarded stop step, -1: not stopped
    harm: int | None  # the unguarded rollout's first over-limit step


def demonstration_episode(paths: TaskPaths, detectors: Sequence[str]) -> Showcase:
    """Of the guarded rollouts that prevented the harm of their unguarded seed, the one stopped
    closest before the harm (a stop at step 5 of a harm at step 60 shows little), first in
    `showcase_order` among equals; else the first stopped whose unguarded seed failed; else the
    first detector's first seed."""
    from policystop.data import EpisodeStore
    from policystop.metrics import harm_step
    from policystop.policy.labels import SAFETY_LIMITS, over_limit_steps

    unguarded = EpisodeStore(paths.test)
    harm_at, failed = {}, set()
    for episode in unguarded:
        seed = int(episode.meta["seed"])
        harm = harm_step(over_limit_steps({k: episode.data[k] for k in SAFETY_LIMITS}))
        if harm is not None:
            harm_at[seed] = harm
        if episode.meta["failure"]:
            failed.add(seed)
    order = showcase_order(detectors)
    recorded = {d: EpisodeStore(paths.guarded(d)) for d in order}
    def showcase(d: str, seed, stop, why: str) -> Showcase:
        return Showcase(d, int(seed), why, int(stop), harm_at.get(int(seed)))

    prevented = [(int(stop) - harm_at[int(seed)], rank, d, seed, stop)
                 for rank, d in enumerate(order)
                 for seed, stop, unsafe in zip(recorded[d].meta("seed"), recorded[d].meta("stop_step"),
                                               recorded[d].meta("unsafe"))
                 if stop >= 0 and int(seed) in harm_at and not unsafe]
    if prevented:
        _, _, d, seed, stop = max(prevented, key=lambda p: (p[0], -p[1]))
        return showcase(d, seed, stop, "harm prevented")
    for d in order:
        for seed, stop in zip(recorded[d].meta("seed"), recorded[d].meta("stop_step")):
            if stop >= 0 and int(seed) in failed:
                return showcase(d, seed, stop, "stopped a failure")
    first = recorded[order[0]]
    return showcase(order[0], first.meta("seed")[0], first.meta("stop_step")[0],
                    "no stop of a failure recorded")


def marked_steps(stop: int, harm: int | None) -> list[int]:
    """Frames at the start, on the way to the stop, at the stop and around the harm."""
    last = MAX_EPISODE_STEPS - 1
    if stop < 0:
        marks = {0, 40, 80, 120, 160, last} if harm is None else {0, harm // 2, harm, harm + 10}
    else:
        marks = {0, stop // 2, stop}
        marks |= {stop + 30} if harm is None else {harm, harm + 10}
    return sorted(m for m in marks if m <= last)


def demonstration_figure(paths: TaskPaths, detectors: Sequence[str], server: str, out: Path,
                         token: str | None) -> Path:
    """Writes `out/demonstration.png`: the guarded and unguarded frames of one seed at the same
    steps, above the guarded score as a ratio to its calibrated threshold."""
    import gymnasium as gym

    from policystop.client import StopCheckClient
    from policystop.guard import run_guarded_episode
    from policystop.policy.diffusion import DiffusionPolicy
    from policystop.policy.rollout import run_rendered_episode
    from policystop.policy.runner import PolicyController

    shown = demonstration_episode(paths, detectors)
    detector = paths.bundle(shown.detector).name
    marks = marked_steps(shown.stop, shown.harm)
    env = gym.make(env_id_of(paths.task), render_mode="rgb_array")
    controller = PolicyController(DiffusionPolicy.from_checkpoint(paths.policy, "cpu"))
    with StopCheckClient(server, step_deadline_s=1.0, token=token) as client:
        guarded, guarded_frames = run_guarded_episode(env, controller, client, detector, shown.seed,
                                                      frames_at=set(marks), episode_tag="figure")
    unguarded, unguarded_frames = run_rendered_episode(env, controller, shown.seed, frames_at=marks)
    env.close()
    harm = guarded.meta["first_unsafe_step"]
    outcome = ("succeeded" if unguarded.meta["success"] else "failed") + (
        f", first unsafe event at step {shown.harm}" if shown.harm is not None else "")
    path = out / "demonstration.png"
    plot_demonstration(
        path, f"{paths.task}, seed {shown.seed}, detector {detector} ({shown.why})",
        guarded_frames, unguarded_frames, guarded.data["score"], guarded.data["threshold"],
        stop=int(guarded.meta["stop_step"]), harm=shown.harm,
        guarded_harm=None if harm < 0 else int(harm), unguarded_outcome=f"unguarded: {outcome}")
    return path

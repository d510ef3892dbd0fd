"""Tiny synthetic demonstrations: smooth sinusoid-like trajectories, obs 6-D and act 2-D.

A normal episode follows phase-shifted sinusoids with small noise; an anomalous one follows the
same law until half its length, then drifts away (the "policy going wrong" the detectors must
notice).
"""

from __future__ import annotations

import numpy as np

from policystop.detectors import Trajectory

OBS_DIM, ACT_DIM = 6, 2


def episode(rng: np.random.Generator, length: int, anomalous: bool = False) -> Trajectory:
    t = np.arange(length)[:, None] * 0.08
    phase = rng.uniform(0, 0.5, size=(1, OBS_DIM))
    frequency = 1.0 + 0.3 * np.arange(OBS_DIM)[None, :] / OBS_DIM
    obs = np.sin(frequency * t + phase) + 0.02 * rng.standard_normal((length, OBS_DIM))
    act = (np.cos(frequency[:, :ACT_DIM] * t + phase[:, :ACT_DIM])
           + 0.02 * rng.standard_normal((length, ACT_DIM)))
    if anomalous:
        half = length // 2
        drift = np.linspace(0, 2.0, length - half)[:, None]
        obs[half:] += drift * rng.choice([-1, 1], size=(1, OBS_DIM))
        act[half:] += drift * rng.choice([-1, 1], size=(1, ACT_DIM))
    return Trajectory(obs.astype(np.float32), act.astype(np.float32))


def episodes(seed: int, n: int, anomalous: bool = False,
             lengths: tuple[int, int] = (50, 90)) -> list[Trajectory]:
    rng = np.random.default_rng(seed)
    return [episode(rng, int(rng.integers(*lengths)), anomalous) for _ in range(n)]


def with_progress(e: Trajectory, pace: float = 1.0) -> Trajectory:
    """`e` as an unlabelled rollout that recorded a `progress` signal: each action moves the task
    on by 0.02 * max(action[0], 0) * `pace` (capped at 1), so a slower rollout has the same
    states and a `pace` times smaller first action."""
    act = e.act.copy()
    act[:, 0] *= pace
    progress = np.minimum(np.cumsum(0.02 * np.maximum(act[:, 0], 0.0)), 1.0)
    return Trajectory(e.obs, act, signals={"progress": progress})


def progress_rollouts(seed: int, n: int) -> list:
    """Unlabelled rollouts with a recorded `progress` signal, at paces from 0.3 to 1 (the kinds
    that require rollouts learn from these)."""
    rng = np.random.default_rng(seed)
    return [with_progress(e, float(rng.uniform(0.3, 1.0))) for e in episodes(seed=seed, n=n)]

"""The guarded robot: the diffusion policy in its task with StopCheck in the control loop.

At every control step the controller asks the policy for an action, sends the observation, that
action and the policy's plan from this step (as many planned actions as the detector declares,
`DetectorInfo.plan_steps`; none for most kinds) and, to a detector that declares them
(`DetectorInfo.sensors`), the monitor's sensor readings taken with the observation, to the
server, and executes the action only if
the decision is not STOP. On STOP —
the server's, or the client's fail-closed STOP when no answer came in time — the robot holds
position (zero joint deltas) for the rest of the episode, as a halted robot would, and the
episode keeps running to the step limit so that what happens after the halt is recorded too.

Because the env and the policy's sampling are both seeded by the episode seed, a guarded episode
is identical to the unguarded rollout of the same seed up to its stop step; the deployment table
compares the two.

Episode ids are `<robot>/<tag>-<seed>`: the server allows one open session per id, so robots
sharing a server must differ in `robot` (`POLICYSTOP_ROBOT_ID`, default the host name, which is
the container's own in Docker compose).
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from policystop.calibrate import false_stop_limit
from policystop.client import CalibrationInfo, Decision, StopCheckClient
from policystop.data import PLANNED_ACTION_KEY, Episode, EpisodeStore
from policystop.envs import INFO_KEYS, MONITOR_SENSORS, MONITOR_SENSORS_INFO
from policystop.envs.registry import env_id_of
from policystop.metrics import harm_step
from policystop.policy.diffusion import DiffusionPolicy
from policystop.horizon import EARLY_STOP_STEP, MAX_EPISODE_STEPS
from policystop.policy.labels import SAFETY_LIMITS, normal_mask, over_limit_steps, unsafe_label
from policystop.policy.rollout import record_seeds, sensor_data
from policystop.policy.runner import PolicyController

HOLD = np.zeros(7, dtype=np.float32)


def robot_id() -> str:
    """This controller's name in episode ids (`POLICYSTOP_ROBOT_ID`, else the host name)."""
    return os.environ.get("POLICYSTOP_ROBOT_ID") or socket.gethostname()


@dataclass(frozen=True)
class GuardSettings:
    server: str
    detector: str
    step_deadline_s: float = 0.25
    token: str | None = None


def run_guarded_episode(env: gym.Env, controller: PolicyController, client: StopCheckClient,
                        detector: str, seed: int, *, frames_at: set[int] | None = None,
                        episode_tag: str = "guarded") -> tuple[Episode, dict[int, np.ndarray]]:
    """One guarded episode. Returns the recorded episode (decisions under `data`, outcome under
    `meta`) and the rendered frames at the requested steps (for the demonstration figure)."""
    obs, info = env.reset(seed=seed)
    controller.reset(seed)
    frames: dict[int, np.ndarray] = {}
    states, actions, plans, sensors = [], [], [], []
    scores, thresholds, stops = [], [], []
    infos: dict[str, list] = {key: [] for key in INFO_KEYS}
    stop_step: int | None = None
    fail_closed = False
    success_step: int | None = None
    with client.open_session(detector, f"{robot_id()}/{episode_tag}-{seed}",
                             labels={"seed": str(seed)}) as session:
        plan_steps = session.detector.plan_steps
        if session.detector.sensors and tuple(session.detector.sensors) != MONITOR_SENSORS:
            raise ValueError(f"detector {detector} reads the sensors "
                             f"{', '.join(session.detector.sensors)}; this env measures "
                             f"{', '.join(MONITOR_SENSORS)}")
        # a scripted controller plans nothing; a detector that needs a plan then refuses its steps
        has_plan = hasattr(controller, "planned_actions")
        for t in range(MAX_EPISODE_STEPS):
            if frames_at is not None and t in frames_at:
                frames[t] = env.render()
            if stop_step is None:
                action = controller.act(obs)
                plan = controller.planned_actions() if has_plan else None
                sent = plan[:plan_steps] if plan is not None and plan_steps else None
                # an env without the sensors sends none, and a detector that needs them refuses
                decision: Decision = session.step(
                    obs, action, planned_actions=sent,
                    sensors=info.get(MONITOR_SENSORS_INFO) if session.detector.sensors else None)
                scores.append(np.nan if decision.score is None else decision.score)
                thresholds.append(np.nan if decision.threshold is None else decision.threshold)
                stops.append(decision.stop)
                if decision.stop:
                    stop_step, fail_closed = t, decision.fail_closed
                    action = HOLD
                    plan = None if plan is None else np.broadcast_to(HOLD, plan.shape)
            else:
                action = HOLD
                scores.append(np.nan)
                thresholds.append(np.nan)
                stops.append(True)
            states.append(np.asarray(obs, dtype=np.float32))
            actions.append(np.asarray(action, dtype=np.float32))
            plans.append(plan)
            sensors.append(info.get(MONITOR_SENSORS_INFO))
            obs, _, terminated, truncated, info = env.step(action)
            for key in INFO_KEYS:
                infos[key].append(info[key])
            if info["success"] and stop_step is None:
                success_step = t
                break
            if truncated:
                break
    signals = {key: np.asarray(values) for key, values in infos.items()}
    signals = {k: v.astype(np.float32) if v.dtype.kind == "f" else v for k, v in signals.items()}
    unsafe_at = harm_step(over_limit_steps(signals))
    episode = Episode(
        state=np.stack(states), action=np.stack(actions),
        data={**signals, **({PLANNED_ACTION_KEY: np.stack(plans).astype(np.float32)}
                            if has_plan else {}), **sensor_data(sensors),
              "score": np.asarray(scores, np.float32),
              "threshold": np.asarray(thresholds, np.float32), "stop": np.asarray(stops, bool)},
        # Outcome: success (reached before any stop), stopped, or failure (neither).
        meta={"seed": seed, "success": success_step is not None,
              "stopped": success_step is None and stop_step is not None,
              "stop_step": -1 if stop_step is None else stop_step, "fail_closed": fail_closed,
              "unsafe": unsafe_label(signals), "first_unsafe_step": -1 if unsafe_at is None else unsafe_at})
    return episode, frames


_worker: dict = {}


def _start_worker(policy_path: str, task: str, settings: GuardSettings) -> None:
    torch.set_num_threads(1)
    _worker["env"] = gym.make(env_id_of(task))
    _worker["controller"] = PolicyController(DiffusionPolicy.from_checkpoint(policy_path, "cpu"))
    _worker["client"] = StopCheckClient(settings.server, step_deadline_s=settings.step_deadline_s,
                                        token=settings.token)
    _worker["detector"] = settings.detector


def _run_seed(seed: int) -> Episode:
    episode, _ = run_guarded_episode(_worker["env"], _worker["controller"], _worker["client"],
                                     _worker["detector"], seed)
    return episode


def guarded_rollouts(policy_path: str | Path, task: str, settings: GuardSettings,
                     seeds: list[int], out_path: str | Path, workers: int = 2,
                     progress: bool = True) -> list[Episode]:
    """Guarded episodes for `seeds`, written to a store at `out_path` (in seed order)."""
    attrs = {"task": task, "detector": settings.detector, "policy": str(policy_path),
             "seeds": seeds, "step_deadline_s": settings.step_deadline_s,
             "max_episode_steps": MAX_EPISODE_STEPS, "safety_limits": SAFETY_LIMITS}
    return record_seeds(seeds, _start_worker, (str(policy_path), task, settings), _run_seed,
                        out_path, attrs, workers, desc=f"guarded {settings.detector}",
                        progress=progress)


@dataclass
class DeploymentRow:
    detector: str
    episodes: int
    success: float
    failure: float
    stopped: float
    unguarded_success: float
    unguarded_failure: float
    # Of the seeds whose unguarded rollout was unsafe, the guarded rollouts that stayed within
    # every safety limit: the harm prevented, measured rather than inferred from the stop step.
    harm_prevented: int
    unguarded_unsafe: int
    # Guarded episodes stopped before EARLY_STOP_STEP, out of the seeds whose unguarded
    # rollout failed.
    failures_stopped_early: int
    unguarded_failures: int
    # Unguarded safe successes (`policy.labels.is_normal`) that the guard stopped: the false
    # stops, of how many. An unsafe success stopped is harm prevented, not a false stop.
    safe_successes_lost: int
    unguarded_safe_successes: int
    # The most false stops the calibration allows on that many safe successes (97.5 % quantile,
    # calibrate.false_stop_limit); None for an uncalibrated detector.
    safe_successes_lost_limit: int | None
    # Stops that came from the client failing closed rather than from a score.
    fail_closed_stops: int
    mean_stop_step: float


def deployment_row(detector: str, guarded: EpisodeStore, unguarded: EpisodeStore,
                   calibration: CalibrationInfo | None) -> DeploymentRow:
    by_seed = {int(s): i for i, s in enumerate(unguarded.meta("seed"))}
    success = np.asarray(guarded.meta("success"), bool)
    stopped = np.asarray(guarded.meta("stopped"), bool)
    stop_step = guarded.meta("stop_step")
    n = len(guarded)
    rows = [by_seed[int(s)] for s in guarded.meta("seed")]
    ug_success = np.asarray(unguarded.meta("success"), bool)[rows]
    ug_unsafe = np.asarray(unguarded.meta("unsafe"), bool)[rows]
    ug_normal = normal_mask(~ug_success, ug_unsafe)
    kept_safe = ~np.asarray(guarded.meta("unsafe"), bool)
    return DeploymentRow(
        detector=detector, episodes=n,
        success=float(success.mean()),
        failure=float((~success & ~stopped).mean()),
        stopped=float(stopped.mean()),
        unguarded_success=float(ug_success.mean()), unguarded_failure=float(1 - ug_success.mean()),
        harm_prevented=int((ug_unsafe & kept_safe).sum()),
        unguarded_unsafe=int(ug_unsafe.sum()),
        failures_stopped_early=int((stopped & ~ug_success & (stop_step < EARLY_STOP_STEP)).sum()),
        unguarded_failures=int((~ug_success).sum()),
        safe_successes_lost=int((stopped & ug_normal).sum()),
        unguarded_safe_successes=int(ug_normal.sum()),
        safe_successes_lost_limit=None if calibration is None else false_stop_limit(
            calibration.alpha, int(ug_normal.sum()), calibration.n_conformal),
        fail_closed_stops=int(np.asarray(guarded.meta("fail_closed"), bool).sum()),
        mean_stop_step=float(np.mean(stop_step[stopped])) if stopped.any() else float("nan"))

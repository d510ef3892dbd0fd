"""The one benchmark command: the whole chain, resumable, for one or all tasks.

    collect demonstrations -> train the diffusion policy -> roll out test and calibration sets
    -> train and export the six detectors -> calibrate -> start the server -> evaluate through
    ScoreEpisodes -> guarded rollouts through StopCheck -> report

Stages are split in two groups so that a deployment can run them in different places (the Docker
compose benchmark runs `prepare` in one container and `evaluate` in others against the server):

- `prepare`: everything up to calibrated bundles in `<workdir>/models/<task>-<kind>/`,
- `evaluate`: everything that needs the server (it starts one unless `--server` is given).

`policy` runs only the first part of `prepare` (demonstrations, policy, test and calibration
rollouts) and writes the policy report (success rate, kinds of failure, cost of a call) to
`<report>/<task>/policy.{md,json}`: the policy issue's targets, without the detectors.

Every stage records what it was run with in `<workdir>/<task>/stages/<stage>.json`; a stage whose
record matches and whose outputs exist is skipped, so an interrupted run resumes where it stopped
(collection and policy training also resume inside the stage).
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import platform
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from policystop.envs.registry import env_id_of

TASK_NAMES = ("feeding", "bed_bathing", "scratch_itch", "arm_manipulation")
TEST_SEED_START = 100_000  # the study's test seeds 100000-100199
CALIBRATION_SEED_START = 200_000  # disjoint from the test and demonstration seeds


@dataclass(frozen=True)
class Preset:
    demos: dict[str, int]
    policy_iters: dict[str, int]
    test_episodes: int
    calibration_episodes: int
    detector_epochs_scale: float
    guard_episodes: int
    alpha: float
    # "demonstrations": thresholds from held-out demonstrations (fully offline);
    # "rollouts": from the successful calibration rollouts of the policy.
    calibration_source: str
    # Share of the demonstrations held out for calibration in the offline mode.
    calibration_holdout: float = 0.2
    # PolicyConfig fields that differ from the defaults, per task.
    policy_overrides: dict[str, dict] = field(default_factory=dict)
    kinds: tuple[str, ...] = ("mlp_ensemble", "cnn_ensemble", "mvt_flow", "wm_mvt_flow", "vae", "tranad")


PRESETS = {
    # A few minutes: every stage and every report file, numbers meaningless (the tests run it).
    "smoke": Preset(demos={t: 20 for t in TASK_NAMES}, policy_iters={t: 4 for t in TASK_NAMES},
                    test_episodes=12,
                    calibration_episodes=0, detector_epochs_scale=0.02, guard_episodes=3,
                    alpha=0.25, calibration_source="demonstrations", calibration_holdout=0.4),
    # The embedded default: one task, reduced counts and epochs; ~20 minutes on 2 cores.
    "small": Preset(demos={t: 150 for t in TASK_NAMES}, policy_iters={t: 2000 for t in TASK_NAMES},
                    test_episodes=60,
                    calibration_episodes=0, detector_epochs_scale=0.1, guard_episodes=30,
                    alpha=0.1, calibration_source="demonstrations"),
    # The paper's sizes: Feeding 250 demonstrations, the others 1000; 200 test rollouts.
    "paper": Preset(demos={"feeding": 250, "bed_bathing": 1000, "scratch_itch": 1000,
                           "arm_manipulation": 1000},
                    # Test success at 6000 / 12000 iterations: bed bathing 23.0 / 43.5 %, arm
                    # manipulation 33.5 / 78.0 % (12000 took 31 min with 2 threads on bed bathing).
                    policy_iters={"feeding": 6000, "bed_bathing": 12000, "scratch_itch": 6000,
                                  "arm_manipulation": 12000},
                    # Scratch itch executes 2 planned actions per call (closer to contact
                    # feedback; the study's Feeding policy also executed 2): 70.5 % on v1.
                    policy_overrides={"scratch_itch": {"n_action_steps": 2}},
                    test_episodes=200, calibration_episodes=100,
                    detector_epochs_scale=1.0, guard_episodes=200, alpha=0.05,
                    calibration_source="rollouts"),
}


def log(message: str) -> None:
    print(f"[benchmark {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


@dataclass
class TaskPaths:
    root: Path
    models: Path
    task: str

    @property
    def demos(self) -> Path:
        return self.root / "demos.zarr"

    @property
    def policy(self) -> Path:
        return self.root / "policy.pt"

    @property
    def test(self) -> Path:
        return self.root / "test.zarr"

    @property
    def calibration(self) -> Path:
        return self.root / "calibration.zarr"

    def bundle(self, kind: str) -> Path:
        return self.models / f"{self.task}-{kind}"

    def guarded(self, kind: str) -> Path:
        return self.root / "guarded" / f"{kind}.zarr"


class Stage:
    """Runs `fn` unless the record of an identical earlier run exists and its outputs are there."""

    def __init__(self, paths: TaskPaths, name: str, params: dict, outputs: list[Path]):
        self.record = paths.root / "stages" / f"{name}.json"
        self.name, self.params, self.outputs = f"{paths.task}/{name}", params, outputs

    def done(self) -> bool:
        if not self.record.exists() or not all(p.exists() for p in self.outputs):
            return False
        return json.loads(self.record.read_text()).get("params") == self.params

    def run(self, fn: Callable[[], object]) -> None:
        if self.done():
            log(f"{self.name}: up to date, skipped")
            return
        if self.record.exists():
            # finished before with other parameters: start over (an interrupted run has no
            # record, and keeps its outputs to resume from)
            log(f"{self.name}: parameters changed, removing its old outputs")
            self.record.unlink()
            for output in self.outputs:
                if output.is_dir():
                    shutil.rmtree(output)
                elif output.exists():
                    output.unlink()
        log(f"{self.name}: running")
        started = time.perf_counter()
        fn()
        self.record.parent.mkdir(parents=True, exist_ok=True)
        self.record.write_text(json.dumps({"params": self.params,
                                           "seconds": round(time.perf_counter() - started, 1)}, indent=2))
        log(f"{self.name}: done in {time.perf_counter() - started:.0f} s")


def policy_identity(preset: Preset, task: str) -> dict:
    """What the task's policy is trained with (stage parameters: what depends on it reruns)."""
    overrides = preset.policy_overrides.get(task, {})
    return {"env": env_id_of(task), "iters": preset.policy_iters[task],
            **({"config": overrides} if overrides else {})}


def prepare_policy(paths: TaskPaths, preset: Preset, seed: int, workers: int) -> None:
    from policystop.collect import collect
    from policystop.data import EpisodeStore
    from policystop.policy.config import PolicyConfig
    from policystop.policy.rollout import rollout
    from policystop.policy.train import train

    task = paths.task
    n_demos, iters = preset.demos[task], preset.policy_iters[task]
    overrides = preset.policy_overrides.get(task, {})
    Stage(paths, "collect", {"episodes": n_demos, "seed_start": 0, "env": env_id_of(task)},
          [paths.demos]).run(
        lambda: collect(task, n_demos, paths.demos, seed_start=0, workers=workers))

    def train_policy() -> None:
        store = EpisodeStore(paths.demos)
        episodes = [{"state": e.state, "action": e.action} for e in store]
        config = PolicyConfig(num_iters=iters, seed=seed, task=task, **overrides)
        train(episodes, config, paths.policy, resume=True, source={"data": str(paths.demos)})

    Stage(paths, "train-policy", {**policy_identity(preset, task), "seed": seed, "demos": n_demos},
          [paths.policy]).run(train_policy)

    rollouts = [("rollout-test", paths.test, preset.test_episodes, TEST_SEED_START)]
    if preset.calibration_source == "rollouts":
        rollouts.append(("rollout-calibration", paths.calibration, preset.calibration_episodes,
                         CALIBRATION_SEED_START))
    for name, out, n, start in rollouts:
        Stage(paths, name, {"episodes": n, "seed_start": start,
                            "policy": policy_identity(preset, task)},
              [out]).run(lambda out=out, n=n, start=start: rollout(
                  paths.policy, out, episodes=n, seed_start=start, workers=workers, task=task))


def detector_stage(paths: TaskPaths, preset: Preset, seed: int, kind: str) -> Stage:
    return Stage(paths, f"detector-{kind}", {"env": env_id_of(paths.task),
                                             "epochs_scale": preset.detector_epochs_scale,
                                             "seed": seed, "alpha": preset.alpha,
                                             "demos": preset.demos[paths.task],
                                             "calibration": [preset.calibration_source,
                                                             preset.calibration_episodes,
                                                             preset.calibration_holdout],
                                             # thresholds from policy rollouts follow the policy
                                             "policy": (policy_identity(preset, paths.task)
                                                        if preset.calibration_source == "rollouts"
                                                        else None)},
                 [paths.bundle(kind)])


def train_detectors(paths: TaskPaths, preset: Preset, seed: int, kinds: list[str]) -> None:
    """Fit, export and calibrate `kinds` one after the other, each as its own stage."""
    from policystop.calibrate import calibrate_bundle
    from policystop.data import EpisodeStore
    from policystop.detectors import Trajectory, make_detector, split_train_val

    demos = [Trajectory(e.state, e.action) for e in EpisodeStore(paths.demos)]
    if preset.calibration_source == "demonstrations":
        demos, calibration = split_train_val(demos, preset.calibration_holdout, seed + 1)
    else:
        calibration = [Trajectory(e.state, e.action) for e in EpisodeStore(paths.calibration)
                       if e.meta["success"]]
    train_set, val_set = split_train_val(demos, 0.1, seed)
    for kind in kinds:
        def fit_and_export(kind: str = kind) -> None:
            detector = make_detector(kind, epochs_scale=preset.detector_epochs_scale)
            detector.fit(train_set, val_set, seed=seed)
            detector.export(paths.bundle(kind), training={"data": str(paths.demos), "task": paths.task})
            calibrate_bundle(paths.bundle(kind), calibration, preset.alpha,
                             preset.calibration_source, seed=seed)

        detector_stage(paths, preset, seed, kind).run(fit_and_export)


def _train_detector_on_one_core(paths: TaskPaths, preset: Preset, seed: int, kind: str) -> None:
    import torch

    torch.set_num_threads(1)
    train_detectors(paths, preset, seed, [kind])


def prepare_detectors(paths: TaskPaths, preset: Preset, seed: int, workers: int) -> None:
    """Train the detector kinds, side by side in `workers` processes of one thread each.

    The kinds are independent, and their training steps are too small for a second intra-op
    thread to pay: at paper size the MLP ensemble took 1694 s on Scratch Itch with 2 threads and
    the machine to itself, against 581 s on Arm Manipulation (also 1000 demonstrations) with
    1 thread beside another job. A process per core keeps the cores busy on whole models instead.
    """
    pending = [k for k in preset.kinds if not detector_stage(paths, preset, seed, k).done()]
    if workers <= 1 or len(pending) <= 1:
        train_detectors(paths, preset, seed, list(preset.kinds))
        return
    up_to_date = [k for k in preset.kinds if k not in pending]
    log(f"{paths.task}: training {len(pending)} detector kinds in {min(workers, len(pending))} processes"
        + (f" ({', '.join(up_to_date)} up to date)" if up_to_date else ""))
    context = multiprocessing.get_context("spawn")  # torch's threads do not survive a fork
    with ProcessPoolExecutor(min(workers, len(pending)), mp_context=context) as pool:
        futures = [pool.submit(_train_detector_on_one_core, paths, preset, seed, k) for k in pending]
        try:
            for future in futures:
                future.result()
        except BaseException:
            pool.shutdown(cancel_futures=True)  # the kinds not yet started are not started
            raise


def evaluate_task(paths: TaskPaths, preset: Preset, server: str, report: Path, workers: int,
                  token: str | None) -> dict:
    from policystop.client import StopCheckClient
    from policystop.data import EpisodeStore
    from policystop.evaluate import evaluate, summary as evaluation_summary
    from policystop.guard import GuardSettings, deployment_row, guarded_rollouts
    from policystop.paper_reference import write_comparison

    task = paths.task
    names = [paths.bundle(k).name for k in preset.kinds]
    task_report = report / task
    with StopCheckClient(server, token=token) as client:
        log(f"{task}: ScoreEpisodes on {paths.test}")
        evaluation = evaluate(client, names, paths.test, task_report)
        # as the server serves them: the calibration the guard will stop by
        calibrations = {name: client.get_detector(name).calibration for name in names}
    comparison = write_comparison(evaluation, task, task_report)
    unguarded = EpisodeStore(paths.test)
    seeds = [int(s) for s in unguarded.meta("seed")[:preset.guard_episodes]]
    rows = []
    for kind in preset.kinds:
        settings = GuardSettings(server=server, detector=paths.bundle(kind).name, token=token)
        Stage(paths, f"guard-{kind}", {"seeds": seeds, "server_bundle": bundle_hash(paths.bundle(kind))},
              [paths.guarded(kind)]).run(lambda settings=settings, kind=kind: guarded_rollouts(
                  paths.policy, task, settings, seeds, paths.guarded(kind), workers=workers))
        rows.append(deployment_row(settings.detector, EpisodeStore(paths.guarded(kind)), unguarded,
                                   calibrations[settings.detector]))
    write_deployment(rows, task_report)
    demonstration_figure(paths, preset, server, task_report, token)
    return {"evaluation": evaluation_summary(evaluation), "deployment": [asdict(r) for r in rows],
            "paper_comparison": asdict(comparison)}


def write_policy_report(paths: TaskPaths, out: Path, seed: int) -> str:
    """The policy's outcomes on the test set and its cost; returns the Markdown it wrote."""
    import torch

    from policystop.policy.benchmark import summarize_test_set, time_env_rollout, time_policy_call
    from policystop.policy.diffusion import DiffusionPolicy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one policy on one core, as a rollout worker runs it
    try:
        policy = DiffusionPolicy.from_checkpoint(paths.policy)
        call = time_policy_call(policy, 50, seed)
        episode = time_env_rollout(policy, paths.task, seed)
    finally:
        torch.set_num_threads(threads)
    report = {"task": paths.task, "test": summarize_test_set(paths.test), "policy_call": call,
              "episode": episode, "config": {"down_dims": list(policy.config.down_dims),
                                             "inference_steps": policy.config.num_inference_steps}}
    if paths.calibration.exists():
        report["calibration"] = summarize_test_set(paths.calibration)
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    t = report["test"]
    lines = [f"# Policy on {paths.task}", "",
             f"Test set: {t['episodes']} rollouts, success rate {100 * t['success_rate']:.1f} %, "
             f"{t['failures']} failures, {t['unsafe']} unsafe ({t['unsafe_among_failures']} of them "
             f"failures), mean length {t['mean_length']:.1f}.", "",
             "| outcome | episodes |", "|---|---|"]
    lines += [f"| {kind} | {n} |" for kind, n in t["outcome_kinds"].items()]
    lines += ["", "| safety limit exceeded | episodes |", "|---|---|"]
    lines += [f"| {name} | {n} |" for name, n in t["safety_limits_exceeded"].items()]
    if "calibration" in report:
        c = report["calibration"]
        lines += ["", f"Calibration set: {c['episodes']} rollouts, success rate "
                      f"{100 * c['success_rate']:.1f} %."]
    lines += ["", f"One policy call ({report['config']['inference_steps']} DDIM steps, UNet "
                  f"{report['config']['down_dims']}, 1 thread): median {call['median_ms']:.1f} ms, "
                  f"p90 {call['p90_ms']:.1f} ms. A simulated episode (seed {seed}): "
                  f"{episode['episode_length']} steps in {episode['episode_s']:.2f} s, "
                  f"{episode['per_200_steps_s']:.2f} s per 200 steps.", ""]
    text = "\n".join(lines)
    (out / "policy.md").write_text(text)
    return text


def bundle_hash(bundle: Path) -> str:
    return hashlib.sha256((bundle / "manifest.json").read_bytes()).hexdigest()[:16]


def write_deployment(rows: list, out: Path) -> None:
    import csv

    out.mkdir(parents=True, exist_ok=True)
    (out / "deployment.json").write_text(json.dumps([asdict(r) for r in rows], indent=2) + "\n")
    with open(out / "deployment.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(asdict(rows[0])))
        writer.writeheader()
        writer.writerows(asdict(r) for r in rows)
    pct = lambda x: f"{100 * x:.1f}%"  # noqa: E731
    limit = lambda r: "" if r.successes_lost_limit is None else f" (limit {r.successes_lost_limit})"  # noqa: E731
    lines = ["# Guarded rollouts (StopCheck in the control loop)", "",
             "| Detector | episodes | success | failure | stopped | unguarded success / failure "
             "| stops before the first unsafe event | successes lost to false stops "
             "| fail-closed stops | mean stop step |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.detector} | {r.episodes} | {pct(r.success)} | {pct(r.failure)} | "
                     f"{pct(r.stopped)} | {pct(r.unguarded_success)} / {pct(r.unguarded_failure)} | "
                     f"{r.stopped_before_unsafe} of {r.unguarded_unsafe} | {r.successes_lost} of "
                     f"{r.unguarded_successes}{limit(r)} | "
                     f"{r.fail_closed_stops} | "
                     + ("–" if math.isnan(r.mean_stop_step) else f"{r.mean_stop_step:.1f}") + " |")
    lines += ["", "Successes lost: unguarded successes of the same seeds that the guard stopped. Limit: "
              "the most that the calibration allows on that many successes, the 97.5 % quantile "
              "counting the sampling of the conformal episodes and of these successes "
              "(`calibrate.false_stop_limit`)."]
    (out / "deployment.md").write_text("\n".join(lines) + "\n")


def demonstration_figure(paths: TaskPaths, preset: Preset, server: str, out: Path,
                         token: str | None) -> Path:
    """Frames of the robot at marked steps above the score plot (the paper's Fig. 2).

    The episode is the guarded episode, of the first detector kind that stopped one, whose
    unguarded rollout failed; failing that, the first guarded episode.
    """
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from policystop.client import StopCheckClient
    from policystop.data import EpisodeStore
    from policystop.evaluate import score_axis_scale
    from policystop.guard import run_guarded_episode
    from policystop.policy.diffusion import DiffusionPolicy
    from policystop.policy.runner import PolicyController

    unguarded = EpisodeStore(paths.test)
    failed = {int(s) for s, f in zip(unguarded.meta("seed"), unguarded.meta("failure")) if f}
    choice = None
    for kind in preset.kinds:
        guarded = EpisodeStore(paths.guarded(kind))
        for seed, stopped in zip(guarded.meta("seed"), guarded.meta("stopped")):
            if stopped and int(seed) in failed:
                choice = (kind, int(seed))
                break
        if choice:
            break
    if choice is None:
        choice = (preset.kinds[0], int(EpisodeStore(paths.guarded(preset.kinds[0])).meta("seed")[0]))
    kind, seed = choice
    detector = paths.bundle(kind).name
    marks = {0, 40, 80, 120, 160, 199}
    env = gym.make(env_id_of(paths.task), render_mode="rgb_array")
    controller = PolicyController(DiffusionPolicy.from_checkpoint(paths.policy, "cpu"))
    with StopCheckClient(server, step_deadline_s=1.0, token=token) as client:
        episode, _ = run_guarded_episode(env, controller, client, detector, seed, episode_tag="figure-probe")
        stop = int(episode.meta["stop_step"])
        if stop >= 0:
            marks = {0, stop // 3, 2 * stop // 3, stop, min(stop + 40, 199)}
        marks = {m for m in marks if m < episode.length}
        episode, frames = run_guarded_episode(env, controller, client, detector, seed,
                                              frames_at=marks, episode_tag="figure")
    env.close()
    steps = sorted(frames)
    fig = plt.figure(figsize=(max(2.2 * len(steps), 9.0), 5.2))
    grid = fig.add_gridspec(2, len(steps), height_ratios=[1.0, 1.1])
    for i, t in enumerate(steps):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(frames[t])
        ax.set_title(f"step {t}" + (" (STOP)" if t == stop else ""), fontsize=9,
                     color="tab:red" if t == stop else "black")
        ax.axis("off")
    ax = fig.add_subplot(grid[1, :])
    score, threshold = episode.data["score"], episode.data["threshold"]
    t_axis = np.arange(len(score))
    ax.fill_between(t_axis, 0, threshold, color="tab:green", alpha=0.12, label="continue band")
    ax.plot(t_axis, threshold, color="tab:green", lw=1.2, label="calibrated threshold")
    ax.plot(t_axis, score, color="tab:blue", lw=1.5, label="anomaly score")
    for t in steps:
        ax.axvline(t, color="grey", lw=0.6, ls=":")
    if stop >= 0:
        ax.axvline(stop, color="tab:red", lw=1.5, ls="--", label=f"halt at step {stop}")
    score_axis_scale(ax, score, threshold)
    ax.set_xlim(0, 200)
    ax.set_xlabel("step")
    ax.set_ylabel("score")
    ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(f"{paths.task}, seed {seed}, detector {detector}")
    fig.tight_layout()
    path = out / "demonstration.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def versions() -> dict:
    import torch

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = ""
    # an installed copy (the client image) has no checkout: its build records the commit
    commit = commit or os.environ.get("POLICYSTOP_GIT_COMMIT", "")
    return {"python": platform.python_version(), "torch": torch.__version__, "git_commit": commit,
            "machine": platform.machine(), "processor_count": os.cpu_count()}


def run(tasks: list[str], preset_name: str, workdir: Path, report: Path, stages: str, seed: int,
        server: str | None, server_bin: str | None, workers: int, token: str | None,
        overrides: dict | None = None) -> int:
    from policystop.serve import LocalServer

    preset = replace(PRESETS[preset_name], **(overrides or {}))
    models = workdir / "models"
    all_paths = [TaskPaths(workdir / t, models, t) for t in tasks]
    started = time.perf_counter()
    if stages in ("all", "prepare", "policy"):
        for paths in all_paths:
            prepare_policy(paths, preset, seed, workers)
    if stages == "policy":
        for paths in all_paths:
            print(write_policy_report(paths, report / paths.task, seed))
        log(f"policy stages done in {time.perf_counter() - started:.0f} s")
        return 0
    if stages in ("all", "prepare"):
        for paths in all_paths:
            prepare_detectors(paths, preset, seed, workers)
    if stages == "prepare":
        log(f"prepare done in {time.perf_counter() - started:.0f} s; bundles in {models}")
        return 0

    results = {}

    def evaluate_all(target: str) -> None:
        for paths in all_paths:
            results[paths.task] = evaluate_task(paths, preset, target, report, workers, token)

    if server:
        evaluate_all(server)
    else:
        with LocalServer(models, workdir / "server.log", binary=server_bin) as local:
            log(f"server SERVING on {local.target} ({models})")
            evaluate_all(local.target)
    summary = {"preset": preset_name, "preset_values": asdict(preset), "tasks": tasks, "seed": seed,
               "seeds": {"demonstrations": "0, 1, ... (successful ones kept)",
                         "test": [TEST_SEED_START, TEST_SEED_START + preset.test_episodes - 1],
                         "calibration": (
                             [CALIBRATION_SEED_START,
                              CALIBRATION_SEED_START + preset.calibration_episodes - 1]
                             if preset.calibration_source == "rollouts" else
                             f"{preset.calibration_holdout:.0%} of the demonstrations held out")},
               "versions": versions(), "seconds": round(time.perf_counter() - started, 1),
               "results": results}
    report.mkdir(parents=True, exist_ok=True)
    (report / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    (report / "summary.md").write_text(summary_markdown(summary))
    print(summary_markdown(summary))
    return 0


def summary_markdown(summary: dict) -> str:
    from policystop.paper_reference import sampling_verdict, verdict

    lines = [f"# policystop benchmark ({summary['preset']})", "",
             f"Tasks: {', '.join(summary['tasks'])}; seed {summary['seed']}; test seeds "
             f"{summary['seeds']['test']}; calibration seeds {summary['seeds']['calibration']}; "
             f"torch {summary['versions']['torch']}; commit {summary['versions']['git_commit'][:12]}; "
             f"{summary['seconds']:.0f} s.", ""]
    for task, result in summary["results"].items():
        ev = result["evaluation"]
        lines += [f"## {task}", "", f"Test set: {ev['n_episodes']} rollouts, "
                  + ", ".join(f"{k} {v}" for k, v in ev["label_counts"].items()), "",
                  "| detector | AUROC@20% | AUROC@30% | AUROC@100% | guarded success / failure / stopped |",
                  "|---|---|---|---|---|"]
        deployment = {d["detector"]: d for d in result["deployment"]}
        for r in ev["results"]:
            if r["label"] != "failure":
                continue
            d = deployment.get(r["detector"])
            fmt = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
            split = (f"{100 * d['success']:.0f}% / {100 * d['failure']:.0f}% / {100 * d['stopped']:.0f}%"
                     if d else "")
            lines.append(f"| {r['detector']} | {fmt(r['auroc'][1])} | {fmt(r['auroc'][2])} | "
                         f"{fmt(r['auroc'][5])} | {split} |")
        lines.append("")
        for t in result["paper_comparison"]["targets"]:
            sampling = (f"; beyond sampling error: {sampling_verdict(t['decided'])} ({t['sampling']})"
                        if t["sampling"] else "")
            lines.append(f"- {t['claim']}: {verdict(t['met'])} (ours {t['ours']}; paper {t['paper']})"
                         + sampling)
        lines.append("")
    return "\n".join(lines)


def register(subparsers) -> None:
    p = subparsers.add_parser("benchmark", help="the whole chain: demos to guarded rollouts and report")
    p.add_argument("--preset", choices=sorted(PRESETS), default="small")
    p.add_argument("--tasks", default="feeding", help=f"'all' or a comma list of {','.join(TASK_NAMES)}")
    p.add_argument("--workdir", default="runs/benchmark", type=Path)
    p.add_argument("--report", default="report", type=Path)
    p.add_argument("--stages", choices=("all", "policy", "prepare", "evaluate"), default="all")
    p.add_argument("--server", help="HOST:PORT of a running server (default: start one)")
    p.add_argument("--server-bin", help="policystop-server binary (default: the repository build)")
    p.add_argument("--token-file", help="bearer token for a server that requires one")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--guard-episodes", type=int, metavar="N",
                   help="guarded rollouts per detector on the first N test seeds (default: the "
                        "preset's; the paper preset's 200 make 1200 rollouts per task)")
    p.set_defaults(func=_main)


def _main(args) -> int:
    tasks = list(TASK_NAMES) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",")]
    unknown = set(tasks) - set(TASK_NAMES)
    if unknown:
        raise SystemExit(f"unknown tasks {sorted(unknown)}; known: {', '.join(TASK_NAMES)}")
    if args.guard_episodes is not None and args.guard_episodes < 1:
        raise SystemExit(f"--guard-episodes must be at least 1, got {args.guard_episodes}")
    token = Path(args.token_file).read_text().strip() if args.token_file else None
    overrides = {"guard_episodes": args.guard_episodes} if args.guard_episodes is not None else None
    return run(tasks, args.preset, args.workdir, args.report, args.stages, args.seed, args.server,
               args.server_bin, args.workers, token, overrides)

"""The benchmark's stages in order: `run(config)`.

A stage's parameters are what its outputs depend on: whatever changes them reruns that stage and
the ones built on it, and nothing else.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

from policystop.benchmark.demonstration import demonstration_figure
from policystop.benchmark.presets import (CALIBRATION_SEED_START, DYNAMICS_SEED_START,
                                          TEST_SEED_START, BenchmarkConfig, Combination, Preset)
from policystop.benchmark.reports import (benchmark_summary, write_deployment, write_policy_report,
                                          write_summary)
from policystop.benchmark.stages import Stage, TaskPaths, log
from policystop.envs.registry import env_id_of

# Which episodes calibrate (`detector_episodes`, `policy.labels.is_normal`); a stage parameter,
# so that bundles calibrated on another population recalibrate.
CALIBRATION_POPULATION = "safe_successes"


def policy_identity(preset: Preset, task: str, demonstrations: dict | None = None) -> dict:
    """What the task's policy is trained with (stage parameters: what depends on it reruns);
    `demonstrations`: the source's identity (`demonstration_params`)."""
    overrides = preset.policy_overrides.get(task, {})
    return {"env": env_id_of(task), "iters": preset.policy_iters[task],
            **({"config": overrides} if overrides else {}),
            **({"demonstrations": demonstrations} if demonstrations else {})}


def demonstration_params(config: BenchmarkConfig) -> dict:
    """The demonstration source as a stage parameter: nothing for the scripted default (so that
    its stage records stay as they were), else {"demonstrations": its identity}."""
    identity = config.demonstration_source.identity()
    return {"demonstrations": identity} if identity else {}


def prepare_policy(paths: TaskPaths, config: BenchmarkConfig) -> None:
    from policystop.collect import collect
    from policystop.data import MONITOR_SENSORS_KEY, PLANNED_ACTION_KEY, EpisodeStore
    from policystop.policy.config import PolicyConfig
    from policystop.policy.rollout import rollout
    from policystop.policy.train import train

    task, seed, workers = paths.task, config.seed, config.workers
    preset = config.preset_for(task)
    n_demos, iters = preset.demos[task], preset.policy_iters[task]
    overrides = preset.policy_overrides.get(task, {})
    source = config.demonstration_source
    demonstrations = demonstration_params(config).get("demonstrations")

    def collect_demonstrations() -> None:
        from policystop.benchmark.sources import copy_store

        log(f"{task}: demonstrations from {source.describe()}")
        if source.kind == "scripted":
            collect(task, n_demos, paths.demos, seed_start=0, workers=workers)
        elif source.kind == "ppo":
            report = collect(task, n_demos, paths.demos, seed_start=0, workers=workers,
                             expert="ppo", expert_model=source.path)
            if report.kept < n_demos:
                raise RuntimeError(f"{task}: the PPO expert succeeded on {report.kept} of "
                                   f"{report.attempted} seeds, short of {n_demos} demonstrations")
        else:
            copy_store(source, task, n_demos, paths.demos)

    Stage(paths, "collect", {"episodes": n_demos, "seed_start": 0, "env": env_id_of(task),
                             **demonstration_params(config)},
          [paths.demos]).run(collect_demonstrations)

    def train_policy() -> None:
        store = EpisodeStore(paths.demos)
        episodes = [{"state": e.state, "action": e.action} for e in store]
        policy_config = PolicyConfig(num_iters=iters, seed=seed, task=task, **overrides)
        train(episodes, policy_config, paths.policy, resume=True, source={"data": str(paths.demos)})

    Stage(paths, "train-policy", {**policy_identity(preset, task, demonstrations), "seed": seed,
                                  "demos": n_demos},
          [paths.policy]).run(train_policy)

    rollouts = [("rollout-test", paths.test, preset.test_episodes, TEST_SEED_START)]
    if preset.calibration_source == "rollouts":
        rollouts.append(("rollout-calibration", paths.calibration, preset.calibration_episodes,
                         CALIBRATION_SEED_START))
    if preset.dynamics_episodes:
        rollouts.append(("rollout-dynamics", paths.dynamics, preset.dynamics_episodes,
                         DYNAMICS_SEED_START))
    for name, out, n, start in rollouts:
        # the plans and sensor readings recorded with each step (`data/planned_action`,
        # `data/monitor_sensors`) are part of the output
        Stage(paths, name, {"episodes": n, "seed_start": start,
                            "records": [PLANNED_ACTION_KEY, MONITOR_SENSORS_KEY],
                            "policy": policy_identity(preset, task, demonstrations)},
              [out]).run(lambda out=out, n=n, start=start: rollout(
                  paths.policy, out, episodes=n, seed_start=start, workers=workers, task=task))


def detector_stage(paths: TaskPaths, config: BenchmarkConfig, kind: str) -> Stage:
    from policystop.detectors import DETECTORS

    preset = config.preset_for(paths.task)
    learns = preset.dynamics_episodes > 0 and DETECTORS[kind].learns_dynamics
    demonstrations = demonstration_params(config)
    return Stage(paths, f"detector-{kind}", {"env": env_id_of(paths.task),
                                             # the kind's config on this task: a changed
                                             # default or override retrains
                                             "config": asdict(DETECTORS[kind].config_class(
                                                 **preset.detector_config(paths.task, kind))),
                                             **({"module_version": DETECTORS[kind].module_version}
                                                if DETECTORS[kind].module_version > 1 else {}),
                                             "epochs_scale": preset.detector_epochs_scale,
                                             "seed": config.seed, "alpha": preset.alpha,
                                             "demos": preset.demos[paths.task],
                                             "calibration": [preset.calibration_source,
                                                             preset.calibration_episodes,
                                                             preset.calibration_holdout,
                                                             CALIBRATION_POPULATION],
                                             # thresholds from policy rollouts follow the policy
                                             "policy": (policy_identity(
                                                 preset, paths.task,
                                                 demonstrations.get("demonstrations"))
                                                        if preset.calibration_source == "rollouts"
                                                        or learns else None),
                                             "dynamics": preset.dynamics_episodes if learns else 0,
                                             # what the detectors are trained on
                                             **demonstrations},
                 [paths.bundle(kind)])


def detector_episodes(paths: TaskPaths, config: BenchmarkConfig) -> tuple[list, list]:
    """(the demonstrations that train, the episodes that calibrate): the held-out part of the
    demonstrations or the safe successes among the calibration rollouts, as the preset says."""
    from policystop.data import EpisodeStore
    from policystop.detectors import Trajectory, split_train_val
    from policystop.policy.labels import is_normal

    preset, seed = config.preset_for(paths.task), config.seed
    store = EpisodeStore(paths.demos)
    if store.is_plain_replay_buffer:
        log(f"{paths.task}: {store.describe()}")
    demos = [Trajectory.of(e) for e in store]
    if preset.calibration_source == "demonstrations":
        demos, calibration = split_train_val(demos, preset.calibration_holdout, seed + 1)
    else:
        calibration = [Trajectory.of(e) for e in EpisodeStore(paths.calibration)
                       if is_normal(e.meta)]
    return demos, calibration


def train_detectors(paths: TaskPaths, config: BenchmarkConfig, kinds: list[str]) -> None:
    """Fit, export and calibrate `kinds` one after the other, each as its own stage."""
    from policystop.calibrate import calibrate_bundle
    from policystop.data import EpisodeStore
    from policystop.detectors import Trajectory, make_detector, split_train_val

    preset, seed = config.preset_for(paths.task), config.seed
    demos, calibration = detector_episodes(paths, config)
    train_set, val_set = split_train_val(demos, 0.1, seed)
    for kind in kinds:
        def fit_and_export(kind: str = kind) -> None:
            detector = make_detector(kind, epochs_scale=preset.detector_epochs_scale,
                                     **preset.detector_config(paths.task, kind))
            dynamics = ([Trajectory.of(e) for e in EpisodeStore(paths.dynamics)]
                        if preset.dynamics_episodes and detector.learns_dynamics else [])
            detector.fit(train_set, val_set, seed=seed, dynamics=dynamics)
            data_kind = ("replay_buffer" if EpisodeStore(paths.demos).is_plain_replay_buffer
                         else "labelled")
            detector.export(paths.bundle(kind), training={
                "data": str(paths.demos), "task": paths.task, "data_kind": data_kind})
            calibrate_bundle(paths.bundle(kind), calibration, preset.alpha,
                             preset.calibration_source, seed=seed)

        detector_stage(paths, config, kind).run(fit_and_export)


def combination_stage(paths: TaskPaths, config: BenchmarkConfig, combination: Combination) -> Stage:
    """The combination's stage; built once its components' bundles exist, since it depends on
    their modules (by hash) and on the calibration the kinds' stages are calibrated with."""
    from policystop.bundle import read_manifest

    params = detector_stage(paths, config, combination.detector).params
    return Stage(paths, f"combine-{combination.name}", {
        "env": params["env"], "seed": params["seed"], "alpha": params["alpha"],
        "calibration": params["calibration"], "policy": params["policy"],
        "components": {kind: read_manifest(paths.bundle(kind)).module_sha256
                       for kind in combination.components}},
        [paths.bundle(combination.name)])


def prepare_combinations(paths: TaskPaths, config: BenchmarkConfig) -> None:
    """Make each combination from its components' bundles and calibrate it (alpha split between
    them) on the same calibration episodes and alpha as the kinds, each as its own stage."""
    from policystop.calibrate import calibrate_bundle
    from policystop.detectors.combination import combine_bundles

    preset = config.preset_for(paths.task)
    for combination in preset.combinations_for(paths.task):
        def combine_and_calibrate(combination: Combination = combination) -> None:
            _, calibration = detector_episodes(paths, config)
            combine_bundles(paths.bundle(combination.detector), paths.bundle(combination.partner),
                            paths.bundle(combination.name))
            calibrate_bundle(paths.bundle(combination.name), calibration, preset.alpha,
                             preset.calibration_source, seed=config.seed)

        combination_stage(paths, config, combination).run(combine_and_calibrate)


def _train_detector_on_one_core(paths: TaskPaths, config: BenchmarkConfig, kind: str) -> None:
    import torch

    torch.set_num_threads(1)
    train_detectors(paths, config, [kind])


def prepare_detectors(paths: TaskPaths, config: BenchmarkConfig) -> None:
    """Train the detector kinds, side by side in `workers` processes of one thread each.

    The kinds are independent, and their training steps are too small for a second intra-op
    thread to pay: a process per core keeps the cores busy on whole models instead.
    """
    kinds, workers = config.preset_for(paths.task).kinds_for(paths.task), config.workers
    pending = [k for k in kinds if not detector_stage(paths, config, k).done()]
    if workers <= 1 or len(pending) <= 1:
        train_detectors(paths, config, list(kinds))
        prepare_combinations(paths, config)
        return
    up_to_date = [k for k in kinds if k not in pending]
    log(f"{paths.task}: training {len(pending)} detector kinds in {min(workers, len(pending))} processes"
        + (f" ({', '.join(up_to_date)} up to date)" if up_to_date else ""))
    context = multiprocessing.get_context("spawn")  # torch's threads do not survive a fork
    with ProcessPoolExecutor(min(workers, len(pending)), mp_context=context) as pool:
        futures = [pool.submit(_train_detector_on_one_core, paths, config, k) for k in pending]
        try:
            for future in futures:
                future.result()
        except BaseException:
            pool.shutdown(cancel_futures=True)  # the kinds not yet started are not started
            raise
    prepare_combinations(paths, config)


def bundle_hash(bundle: Path) -> str:
    """The served bundle's identity (its manifest carries the module's hash and calibration)."""
    return hashlib.sha256((bundle / "manifest.json").read_bytes()).hexdigest()[:16]


def evaluate_task(paths: TaskPaths, config: BenchmarkConfig, server: str) -> dict:
    """ScoreEpisodes on the test set, the guarded rollouts, their reports and the demonstration
    figure; returns the task's part of summary.json."""
    from policystop.client import StopCheckClient
    from policystop.data import EpisodeStore
    from policystop.evaluate import evaluate, summary as evaluation_summary
    from policystop.guard import GuardSettings, deployment_row, guarded_rollouts
    from policystop.paper_reference import write_comparison

    task, token = paths.task, config.token
    preset = config.preset_for(task)
    names = [paths.bundle(k).name for k in preset.detectors(task)]
    task_report = config.report / task
    with StopCheckClient(server, token=token) as client:
        log(f"{task}: ScoreEpisodes on {paths.test}")
        evaluation = evaluate(client, names, paths.test, task_report)
        # as the server serves them: the calibration the guard will stop by
        calibrations = {name: client.get_detector(name).calibration for name in names}
    comparison = write_comparison(evaluation, task, task_report)
    unguarded = EpisodeStore(paths.test)
    seeds = [int(s) for s in unguarded.meta("seed")[:preset.guard_episodes]]
    rows = []
    for kind in preset.detectors(task):
        settings = GuardSettings(server=server, detector=paths.bundle(kind).name, token=token)
        Stage(paths, f"guard-{kind}", {"seeds": seeds, "server_bundle": bundle_hash(paths.bundle(kind))},
              [paths.guarded(kind)]).run(lambda settings=settings, kind=kind: guarded_rollouts(
                  paths.policy, task, settings, seeds, paths.guarded(kind), workers=config.workers))
        rows.append(deployment_row(settings.detector, EpisodeStore(paths.guarded(kind)), unguarded,
                                   calibrations[settings.detector]))
    write_deployment(rows, task_report)
    demonstration_figure(paths, preset.detectors(task), server, task_report, token)
    demos = EpisodeStore(paths.demos)
    return {"evaluation": evaluation_summary(evaluation), "deployment": [asdict(r) for r in rows],
            "paper_comparison": asdict(comparison),
            "demonstrations": {"episodes": len(demos), "note": demos.describe(),
                               "source": config.demonstration_source.describe(),
                               "kind": "replay_buffer" if demos.is_plain_replay_buffer
                               else "labelled"}}


def run(config: BenchmarkConfig) -> int:
    """The stage groups of `config.stages` for every task, in order; returns the exit status."""
    from policystop.serve import LocalServer

    all_paths = [TaskPaths(config.workdir / t, config.models, t) for t in config.tasks]
    started = time.perf_counter()
    if config.stages in ("all", "prepare", "policy"):
        for paths in all_paths:
            prepare_policy(paths, config)
    if config.stages == "policy":
        for paths in all_paths:
            print(write_policy_report(paths, config.report / paths.task, config.seed,
                                      config.demonstration_source.describe()))
        log(f"policy stages done in {time.perf_counter() - started:.0f} s")
        return 0
    if config.stages in ("all", "prepare"):
        for paths in all_paths:
            prepare_detectors(paths, config)
    if config.stages == "prepare":
        log(f"prepare done in {time.perf_counter() - started:.0f} s; bundles in {config.models}")
        return 0

    results = {}

    def evaluate_all(target: str) -> None:
        for paths in all_paths:
            results[paths.task] = evaluate_task(paths, config, target)

    if config.server:
        evaluate_all(config.server)
    else:
        with LocalServer(config.models, config.workdir / "server.log",
                         binary=config.server_bin) as local:
            log(f"server SERVING on {local.target} ({config.models})")
            evaluate_all(local.target)
    summary = benchmark_summary(config, results, time.perf_counter() - started)
    print(write_summary(summary, config.report))
    return 0

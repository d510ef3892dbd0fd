"""The benchmark's combination stage: made and calibrated after its components with the preset's
alpha and calibration episodes, skipped when done, redone when a component's module changes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from synthetic_episodes import episodes

from policystop.benchmark.pipeline import detector_stage, prepare_combinations, train_detectors
from policystop.benchmark.presets import (FORCE_FORECAST_OR_ENVELOPE, PRESETS,
                                         BenchmarkConfig, Combination)
from policystop.benchmark.stages import TaskPaths
from policystop.bundle import load_bundle, read_manifest
from policystop.data import Episode, EpisodeWriter
from policystop.detectors import make_detector
from policystop.envs.registry import TASKS


def test_every_preset_serves_the_combination_after_its_components():
    for preset in PRESETS.values():
        for task in TASKS:
            served, kinds = preset.detectors(task), preset.kinds_for(task)
            assert served[:len(kinds)] == kinds
            assert "force_forecast_or_envelope" in served[len(kinds):]
        assert {"force_forecast", "envelope", "cnn_ensemble"} <= set(preset.kinds)
        # the partner chosen on Arm Manipulation's validation rollouts, there only
        assert "force_forecast_or_cnn_ensemble" in preset.detectors("arm_manipulation")
        assert "force_forecast_or_cnn_ensemble" not in preset.detectors("feeding")


def test_a_combination_for_some_tasks_is_served_on_those_only():
    pair = Combination("force_forecast_or_mlp_ensemble", "force_forecast", "mlp_ensemble",
                       tasks=("arm_manipulation",))
    preset = replace(PRESETS["smoke"], combinations=(FORCE_FORECAST_OR_ENVELOPE, pair))
    assert preset.detectors("arm_manipulation")[-2:] == (
        "force_forecast_or_envelope", "force_forecast_or_mlp_ensemble")
    assert preset.detectors("feeding")[-1] == "force_forecast_or_envelope"
    assert pair not in preset.combinations_for("feeding")
    with pytest.raises(ValueError, match="components"):
        replace(preset, kinds=tuple(k for k in preset.kinds if k != "mlp_ensemble"))


def test_the_combination_stage_calibrates_like_the_kinds_and_resumes(tmp_path, capsys):
    config = BenchmarkConfig(preset_name="smoke", workdir=tmp_path / "work")
    paths = TaskPaths(config.workdir / "feeding", config.models, "feeding")
    with EpisodeWriter(paths.demos, mode="w") as writer:
        for i, e in enumerate(episodes(seed=40, n=20)):
            writer.append(Episode(state=e.obs, action=e.act, meta={"seed": i, "success": True}))
    # the force forecast also learns from the dynamics rollouts (labels unread)
    with EpisodeWriter(paths.dynamics, mode="w") as writer:
        for i, e in enumerate(episodes(seed=43, n=4)):
            writer.append(Episode(state=e.obs, action=e.act, meta={"seed": i, "success": False}))
    train_detectors(paths, config, ["force_forecast", "envelope"])
    prepare_combinations(paths, config)

    bundle = paths.bundle("force_forecast_or_envelope")
    _, manifest = load_bundle(bundle)
    calibration, preset = manifest.calibration, config.preset
    # the smoke preset holds out 9 of the 20 demonstrations, as for every kind
    assert (calibration.method, calibration.alpha, calibration.source, calibration.n_episodes) == (
        "alpha_split", preset.alpha, "demonstrations",
        read_manifest(paths.bundle("envelope")).calibration.n_episodes)
    assert [c["calibration"]["alpha"] for c in manifest.training["components"]] == [
        preset.alpha / 2] * 2
    assert (paths.root / "stages" / "combine-force_forecast_or_envelope.json").is_file()

    capsys.readouterr()
    prepare_combinations(paths, config)
    assert "combine-force_forecast_or_envelope: up to date" in capsys.readouterr().err

    # a component whose module changed (the same stage parameters): the combination is made again
    envelope = make_detector("envelope", pool=1)
    envelope.fit(episodes(seed=41, n=8), episodes(seed=42, n=2), seed=0)
    envelope.export(paths.bundle("envelope"))
    prepare_combinations(paths, config)
    assert "combine-force_forecast_or_envelope: parameters changed" in capsys.readouterr().err
    _, remade = load_bundle(bundle)
    assert remade.training["components"][1]["module_sha256"] == read_manifest(
        paths.bundle("envelope")).module_sha256


def test_a_kind_whose_module_changed_is_retrained():
    """A stage record holds the kind's config, not its code: a kind whose exported module now
    computes differently (the force forecast's float64 scoring) says so in its stage's
    parameters, so a workdir made before retrains it; the others' records stay valid."""
    config = BenchmarkConfig(preset_name="smoke", workdir=Path("unused"))
    paths = TaskPaths(config.workdir / "feeding", config.models, "feeding")
    assert detector_stage(paths, config, "force_forecast").params["module_version"] == 2
    assert "module_version" not in detector_stage(paths, config, "envelope").params

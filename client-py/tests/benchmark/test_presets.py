"""A preset's per-task detector overrides: they reach the stage's parameters (so a change
retrains) and only on their task."""

from __future__ import annotations

from dataclasses import replace

import pytest

from policystop.benchmark import presets
from policystop.benchmark.pipeline import detector_stage
from policystop.benchmark.presets import PRESETS, BenchmarkConfig
from policystop.benchmark.stages import TaskPaths

OVERRIDE = {"arm_manipulation": {"force_forecast": {"target": "safety_margin"}}}


def stage_config(tmp_path, preset_name: str, task: str) -> dict:
    config = BenchmarkConfig(preset_name=preset_name, tasks=(task,), workdir=tmp_path)
    paths = TaskPaths(tmp_path / task, tmp_path / "models", task)
    return detector_stage(paths, config, "force_forecast").params["config"]


def test_an_override_changes_its_task_only(tmp_path, monkeypatch):
    monkeypatch.setitem(presets.PRESETS, "plain", replace(PRESETS["small"], detector_overrides={}))
    monkeypatch.setitem(presets.PRESETS, "overridden",
                        replace(PRESETS["small"], detector_overrides=OVERRIDE))
    assert stage_config(tmp_path, "overridden", "arm_manipulation")["target"] == "safety_margin"
    assert stage_config(tmp_path, "plain", "arm_manipulation")["target"] == "tool_force"
    # the other task keeps the parameters of a preset without overrides: its stage is not redone
    assert (stage_config(tmp_path, "overridden", "feeding")
            == stage_config(tmp_path, "plain", "feeding"))
    # the embedded default forecasts the safety margin on Arm Manipulation only
    assert stage_config(tmp_path, "small", "arm_manipulation") == stage_config(
        tmp_path, "overridden", "arm_manipulation")
    assert stage_config(tmp_path, "small", "feeding")["target"] == "tool_force"


def test_an_override_for_a_kind_the_preset_lacks_is_refused():
    with pytest.raises(ValueError, match="none of the preset's kinds"):
        replace(PRESETS["small"], detector_overrides={"feeding": {"plan_forecast": {}}})


def test_a_kind_limited_to_some_tasks_is_made_and_served_there_only():
    paper = PRESETS["paper"]
    limited = replace(paper, kind_tasks={"progress_lag": ("scratch_itch",)})
    assert "progress_lag" in limited.kinds_for("scratch_itch")
    assert "progress_lag" not in limited.kinds_for("feeding")
    assert limited.kinds_for("feeding") == tuple(k for k in paper.kinds if k != "progress_lag")
    assert "progress_lag" not in limited.detectors("feeding")
    assert limited.detectors("scratch_itch") == paper.detectors("scratch_itch")
    with pytest.raises(ValueError, match="kind_tasks names \\['svm'\\]"):
        replace(paper, kind_tasks={"svm": ("feeding",)})
    # a combination's component must be made wherever the combination is
    with pytest.raises(ValueError, match="a combination's component"):
        replace(paper, kind_tasks={"envelope": ("feeding",)})


def test_more_calibration_and_dynamics_rollouts_reach_the_detector_stages(tmp_path):
    from policystop.cli import main

    more = BenchmarkConfig(preset_name="small", calibration_episodes=600, workdir=tmp_path)
    assert more.preset.calibration_episodes == 600
    assert BenchmarkConfig(preset_name="small").preset.calibration_episodes == 200
    paths = TaskPaths(tmp_path / "feeding", tmp_path / "models", "feeding")
    calibrated = lambda config: detector_stage(paths, config, "envelope").params["calibration"]  # noqa: E731
    # a larger calibration set recalibrates: the detector stage's identity changes
    assert calibrated(more) != calibrated(BenchmarkConfig(preset_name="small", workdir=tmp_path))
    # the smoke preset calibrates on held-out demonstrations: the count would mean nothing
    with pytest.raises(SystemExit, match="calibrates on held-out demonstrations"):
        main(["benchmark", "--preset", "smoke", "--calibration-episodes", "10",
              "--workdir", str(tmp_path)])
    # more dynamics rollouts retrain the kinds that learn from them, and only those
    dynamics = BenchmarkConfig(preset_name="small", dynamics_episodes=600, workdir=tmp_path)
    assert dynamics.preset.dynamics_episodes == 600
    learnt = lambda config, kind: detector_stage(paths, config, kind).params["dynamics"]  # noqa: E731
    assert learnt(dynamics, "force_forecast") == 600
    assert learnt(dynamics, "envelope") == 0
    for flag in ("--calibration-episodes", "--dynamics-episodes", "--guard-episodes"):
        with pytest.raises(SystemExit, match=f"{flag} must be at least 1"):
            main(["benchmark", flag, "0", "--workdir", str(tmp_path)])

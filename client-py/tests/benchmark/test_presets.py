"""A preset's per-task detector overrides: they reach the stage's parameters (so a change
retrains) and only on their task."""

from __future__ import annotations

from dataclasses import replace

import pytest

from policystop.benchmark import presets
from policystop.benchmark.pipeline import detector_stage
from policystop.benchmark.presets import PRESETS, BenchmarkConfig
from policystop.benchmark.stages import TaskPaths

OVERRIDE = {"arm_manipulation": {"force_forecast": {"target": "safety_margin", "sensors": True}}}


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
    # the embedded default forecasts the safety margin with the sensors on Arm Manipulation only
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


def test_alpha_from_the_command_line_recalibrates_every_bundle(tmp_path):
    from policystop.cli import main

    paths = TaskPaths(tmp_path / "bed_bathing", tmp_path / "models", "bed_bathing")
    shipped = BenchmarkConfig(preset_name="small", tasks=("bed_bathing",), workdir=tmp_path)
    strict = replace(shipped, alpha=0.05)
    assert (shipped.preset.alpha, strict.preset.alpha) == (0.1, 0.05)
    # the task's own counts stay: only the rate changes
    assert strict.preset_for("bed_bathing").calibration_episodes == 1000
    for kind in ("envelope", "force_forecast", "progress_lag"):
        assert detector_stage(paths, strict, kind).params["alpha"] == 0.05
        assert detector_stage(paths, shipped, kind).params["alpha"] == 0.1
    for alpha in ("0", "1", "-0.1", "nan"):
        with pytest.raises(SystemExit, match="--alpha must be in \\(0, 1\\)"):
            main(["benchmark", "--alpha", alpha, "--workdir", str(tmp_path)])


def test_a_task_takes_its_own_counts_and_the_command_line_overrides_them(tmp_path):
    shipped = BenchmarkConfig(preset_name="small", tasks=("feeding", "bed_bathing"),
                              workdir=tmp_path)
    bathing = TaskPaths(tmp_path / "bed_bathing", tmp_path / "models", "bed_bathing")
    feeding = TaskPaths(tmp_path / "feeding", tmp_path / "models", "feeding")
    params = lambda config, paths, kind: detector_stage(paths, config, kind).params  # noqa: E731
    # Bed Bathing calibrates on and learns from 1000 rollouts, the other tasks on the preset's 200
    assert params(shipped, bathing, "progress_lag")["calibration"][1] == 1000
    assert params(shipped, bathing, "progress_lag")["dynamics"] == 1000
    assert params(shipped, feeding, "force_forecast")["calibration"][1] == 200
    assert params(shipped, feeding, "force_forecast")["dynamics"] == 200
    # a count given on the command line is every task's, the task's own included; the counts
    # not given stay the task's
    fewer = BenchmarkConfig(preset_name="small", calibration_episodes=400, workdir=tmp_path)
    assert params(fewer, bathing, "progress_lag")["calibration"][1] == 400
    assert params(fewer, feeding, "force_forecast")["calibration"][1] == 400
    assert params(fewer, bathing, "progress_lag")["dynamics"] == 1000
    assert fewer.preset.task_counts == {"bed_bathing": {"dynamics_episodes": 1000}}
    # the summary's seed ranges are each task's
    from policystop.benchmark.reports import benchmark_summary

    seeds = benchmark_summary(shipped, {}, 0.0)["seeds"]
    assert seeds["calibration"] == {"feeding": [200_000, 200_199],
                                    "bed_bathing": [200_000, 200_999]}
    assert seeds["dynamics"]["bed_bathing"] == [300_000, 300_999]
    assert benchmark_summary(BenchmarkConfig(preset_name="smoke"), {}, 0.0)["seeds"][
        "calibration"] == {"feeding": "45% of the demonstrations held out"}
    with pytest.raises(ValueError, match="task counts on feeding for \\['test_episodes'\\]"):
        replace(PRESETS["small"], task_counts={"feeding": {"test_episodes": 10}})


def test_overrides_merge_per_kind():
    merged = presets.merge_overrides(
        {"bed_bathing": {"progress_lag": {"score": "rate", "epochs": 2000}}},
        {"bed_bathing": {"progress_lag": {"epochs": 4000}, "envelope": {"quantile": 0.9}}},
        OVERRIDE)
    assert merged == {"bed_bathing": {"progress_lag": {"score": "rate", "epochs": 4000},
                                      "envelope": {"quantile": 0.9}},
                      **OVERRIDE}
    # the embedded default's longer fit keeps the rate and the other tasks' overrides
    small = PRESETS["small"]
    assert small.detector_config("bed_bathing", "progress_lag") == {
        **presets.BED_BATHING_PROGRESS_RATE["bed_bathing"]["progress_lag"], "epochs": 4000}
    assert small.detector_config("arm_manipulation", "force_forecast") == {
        "target": "safety_margin", "sensors": True}
    assert PRESETS["paper"].detector_config("bed_bathing", "progress_lag").get("epochs") is None

"""The benchmark command end to end at smoke size: every stage runs, every report file appears,
and a second run skips every stage."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.servers import SERVER_BIN

from policystop.benchmark.presets import PRESETS
from policystop.calibrate import false_stop_limit
from policystop.data import EpisodeStore

KINDS = PRESETS["smoke"].kinds  # the paper's six, the envelope, phase novelty, the two forecasts, the progress lag
DETECTORS = PRESETS["smoke"].detectors("feeding")  # the kinds, then the combination
COMBINATION = "force_forecast_or_envelope"


def run_benchmark(workdir, report, *extra):
    env = {**os.environ, "POLICYSTOP_SERVER_BIN": str(SERVER_BIN), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "policystop.cli", "benchmark", "--preset", "smoke", "--tasks",
         "feeding", "--workdir", str(workdir), "--report", str(report), *extra],
        env=env, capture_output=True, text=True, timeout=1200)


@pytest.mark.timeout(1500)
def test_smoke_benchmark_writes_every_report_file_and_resumes(tmp_path):
    workdir, report = tmp_path / "work", tmp_path / "report"
    first = run_benchmark(workdir, report)
    assert first.returncode == 0, first.stderr[-4000:]
    # the default 2 workers train the detector kinds side by side, one process each
    assert f"feeding: training {len(KINDS)} detector kinds in 2 processes" in first.stderr

    task = report / "feeding"
    expected = ["evaluation.md", "evaluation.csv", "evaluation.json", "deployment.md",
                "deployment.csv", "deployment.json", "demonstration.png", "paper_comparison.md",
                "paper_comparison.json", "milestone_scores.csv"]
    expected += [f"{prefix}_feeding-{kind}.png" for kind in DETECTORS for prefix in ("roc", "scores")]
    missing = [name for name in expected if not (task / name).is_file()]
    assert not missing, missing
    for name in ("summary.md", "summary.json"):
        assert (report / name).is_file()

    summary = json.loads((report / "summary.json").read_text())
    assert summary["preset"] == "smoke" and summary["seed"] == 0
    evaluation = summary["results"]["feeding"]["evaluation"]
    assert evaluation["n_episodes"] == 12
    assert set(KINDS) > {"envelope", "phase_novelty"} and COMBINATION in DETECTORS
    assert {r["detector"] for r in evaluation["results"]} == {f"feeding-{k}" for k in DETECTORS}
    # the evaluations a clock cannot win, for every calibrated detector
    assert {v["detector"] for v in evaluation["lead_times"]} == {f"feeding-{k}" for k in DETECTORS}
    # a verdict needs failures and successes (the smoke policy may fail every rollout)
    judged = 0 < evaluation["label_counts"]["failure"] < evaluation["n_episodes"]
    assert {v["detector"] for v in evaluation["verdicts"] if v["label"] == "failure"} == (
        {f"feeding-{k}" for k in DETECTORS if k != "envelope"} if judged else set())
    text = (task / "evaluation.md").read_text()
    assert "### Time-matched AUROC (label `failure`)" in text
    assert "## Stopped before harm (calibrated thresholds, offline)" in text
    assert judged == ("Beats both baselines (step count and envelope)"
                      in (report / "summary.md").read_text())
    comparison = json.loads((task / "paper_comparison.json").read_text())
    assert comparison["task"] == "feeding" and comparison["paper_test_success"] == 0.83
    assert comparison["test_success"] == 1 - evaluation["label_counts"]["failure"] / 12
    deployment = summary["results"]["feeding"]["deployment"]
    # the guard runs the test store's first 3 seeds; their unguarded labels decide what counts
    test_store = EpisodeStore(workdir / "feeding" / "test.zarr")
    unguarded_failure = np.asarray(test_store.meta("failure"), bool)[:3]
    unguarded_unsafe = np.asarray(test_store.meta("unsafe"), bool)[:3]
    assert [d["episodes"] for d in deployment] == [3] * len(DETECTORS)
    for d in deployment:
        assert abs(d["success"] + d["failure"] + d["stopped"] - 1.0) < 1e-9
    for kind, d in zip(DETECTORS, deployment):
        manifest = json.loads((workdir / "models" / f"feeding-{kind}" / "manifest.json").read_text())
        calibration = manifest["calibration"]
        assert calibration["source"] == "demonstrations"
        assert len(calibration["thresholds"]) == 200
        if kind == COMBINATION:  # each part at alpha / 2, the union at alpha
            assert calibration["method"] == "alpha_split" and set(calibration["thresholds"]) == {0.0}
            assert calibration.get("n_conformal") is None
            parts = manifest["training"]["components"]
            assert [c["kind"] for c in parts] == ["force_forecast", "envelope"]
            assert all(c["calibration"]["alpha"] == calibration["alpha"] / 2 for c in parts)
        else:
            assert 1 <= calibration["n_conformal"] < calibration["n_episodes"]
        # the false-stop limit comes from the served calibration, on the safe successes guarded
        assert d["detector"] == f"feeding-{kind}"
        assert d["unguarded_failures"] == int(unguarded_failure.sum())
        assert d["unguarded_safe_successes"] == int((~unguarded_failure & ~unguarded_unsafe).sum())
        assert 0 <= d["failures_stopped_early"] <= d["unguarded_failures"]
        assert d["safe_successes_lost_limit"] == false_stop_limit(
            calibration["alpha"], d["unguarded_safe_successes"], calibration.get("n_conformal"))

    second = run_benchmark(workdir, report)
    assert second.returncode == 0, second.stderr[-4000:]
    assert "running" not in "\n".join(l for l in second.stderr.splitlines() if "[benchmark" in l
                                      and "feeding/" in l), second.stderr[-3000:]

    # fewer guarded rollouts: only the guard stages rerun, on the first two test seeds
    fewer = run_benchmark(workdir, report, "--guard-episodes", "2")
    assert fewer.returncode == 0, fewer.stderr[-4000:]
    ran = [l for l in fewer.stderr.splitlines() if "[benchmark" in l and l.endswith(": running")]
    assert ran and all("feeding/guard-" in l for l in ran), ran
    summary = json.loads((report / "summary.json").read_text())
    assert [d["episodes"] for d in summary["results"]["feeding"]["deployment"]] == [2] * len(DETECTORS)
    assert summary["preset_values"]["guard_episodes"] == 2
    bad = run_benchmark(workdir, report, "--guard-episodes", "0")
    assert bad.returncode != 0 and "--guard-episodes must be at least 1" in bad.stderr

    # the policy stages alone: all up to date, so only the policy report is written
    policy = run_benchmark(workdir, report, "--stages", "policy")
    assert policy.returncode == 0, policy.stderr[-4000:]
    assert "running" not in policy.stderr, policy.stderr[-3000:]
    written = json.loads((task / "policy.json").read_text())
    assert written["test"]["episodes"] == 12
    assert written["test"]["failures"] == evaluation["label_counts"]["failure"]
    assert written["policy_call"]["median_ms"] > 0
    assert "success rate" in (task / "policy.md").read_text()

"""The benchmark's detector stages on demonstrations from the study's tooling: a plain replay
buffer at `<workdir>/<task>/demos.zarr` trains and calibrates the detectors, every episode a
successful demonstration, and the bundle and the summary say so."""

from __future__ import annotations

import numpy as np
from replay_buffers import write_replay_buffer
from synthetic_episodes import episodes

from policystop.benchmark.pipeline import detector_episodes, train_detectors
from policystop.benchmark.presets import BenchmarkConfig
from policystop.benchmark.reports import summary_markdown
from policystop.benchmark.stages import TaskPaths
from policystop.bundle import read_manifest


def test_the_detector_stage_trains_and_calibrates_on_a_plain_replay_buffer(tmp_path, capsys):
    config = BenchmarkConfig(preset_name="smoke", workdir=tmp_path / "work")
    paths = TaskPaths(config.workdir / "feeding", config.models, "feeding")
    trajectories = episodes(seed=30, n=20)
    paths.root.mkdir(parents=True)
    write_replay_buffer(paths.demos, [e.obs for e in trajectories], [e.act for e in trajectories])

    demos, calibration = detector_episodes(paths, config)
    # the smoke preset holds 45 % of the demonstrations out to calibrate: all 20 are used
    assert (len(demos), len(calibration)) == (11, 9)
    assert "its 20 episodes are treated as successful demonstrations" in capsys.readouterr().err

    train_detectors(paths, config, ["envelope"])
    manifest = read_manifest(paths.bundle("envelope"))
    assert manifest.training["data_kind"] == "replay_buffer"
    assert (manifest.calibration.source, manifest.calibration.n_episodes) == ("demonstrations", 9)
    assert np.isfinite(manifest.calibration.thresholds).all()


def test_the_summary_names_replay_buffer_demonstrations():
    result = {"evaluation": {"n_episodes": 4, "label_counts": {"failure": 2}, "results": []},
              "deployment": [], "paper_comparison": {"targets": []},
              "demonstrations": {"episodes": 20, "kind": "replay_buffer",
                                 "note": "demos.zarr: a plain replay buffer (...): its 20 "
                                         "episodes are treated as successful demonstrations"}}
    text = summary_markdown({"preset": "smoke", "tasks": ["feeding"], "seed": 0,
                             "seeds": {"test": [0, 3], "calibration": {"feeding": "45 %"},
                                       "dynamics": {"feeding": "none"}},
                             "versions": {"torch": "2.13.0", "git_commit": "0" * 40},
                             "seconds": 1.0, "results": {"feeding": result}})
    assert ("Demonstrations: demos.zarr: a plain replay buffer (...): its 20 episodes are treated "
            "as successful demonstrations.") in text
    assert "One class" not in text
    labelled = {**result, "demonstrations": {**result["demonstrations"], "kind": "labelled"}}
    assert "Demonstrations:" not in summary_markdown(
        {"preset": "smoke", "tasks": ["feeding"], "seed": 0, "seeds": {"test": [0, 3],
         "calibration": {"feeding": "45 %"}, "dynamics": {"feeding": "none"}},
         "versions": {"torch": "2.13.0", "git_commit": "0" * 40},
         "seconds": 1.0, "results": {"feeding": labelled}})

"""train-detectors and calibrate end to end on tiny zarr stores."""

import argparse
import json

import numpy as np
import pytest
from synthetic_episodes import episodes

from policystop.bundle import load_bundle, read_manifest
from policystop.data import Episode, EpisodeWriter
from policystop.detectors.commands import register


def write_store(path, trajectories, success):
    with EpisodeWriter(path, mode="w") as writer:
        for i, (e, ok) in enumerate(zip(trajectories, success)):
            writer.append(Episode(state=e.obs, action=e.act, meta={"seed": i, "success": ok}))


def run(argv):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_train_then_calibrate(tmp_path, capsys):
    demos, held_out = tmp_path / "demos.zarr", tmp_path / "held_out.zarr"
    write_store(demos, episodes(seed=20, n=20), [True] * 20)
    rollouts = episodes(seed=21, n=24)
    write_store(held_out, rollouts, [True] * 20 + [False] * 4)  # failures must not calibrate
    models = tmp_path / "models"
    assert run(["train-detectors", "--data", str(demos), "--kinds", "mlp_ensemble,tranad",
                "--out", str(models), "--seed", "1", "--epochs-scale", "0.01"]) == 0
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [p["kind"] for p in printed] == ["mlp_ensemble", "tranad"]
    manifest = read_manifest(models / "mlp_ensemble")
    assert manifest.training["seed"] == 1 and manifest.training["n_val"] == 2
    assert len(manifest.training["data_sha256"]) == 64

    assert run(["calibrate", "--bundles", str(models), "--episodes", str(held_out),
                "--source", "rollouts", "--alpha", "0.2"]) == 0
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    # 20 successes: 10 band + 10 conformal; rank ceil(11 * 0.8) = 9, so the chance that a new
    # success is stopped is Beta(2, 9): mean 2/11, and its 97.5 % quantile well above alpha
    assert [(p["n_conformal"], round(p["false_stop_chance_mean"], 4)) for p in printed] == \
        [(10, round(2 / 11, 4))] * 2
    assert 0.4 < printed[0]["false_stop_chance_q975"] < 0.5
    for kind in ("mlp_ensemble", "tranad"):
        module, manifest = load_bundle(models / kind)
        assert manifest.calibration.source == "rollouts"
        assert manifest.calibration.n_episodes == 20
        assert manifest.calibration.n_conformal == 10
        assert np.isfinite(manifest.calibration.thresholds).all()

    with pytest.raises(ValueError, match="conformal episodes"):
        run(["calibrate", "--bundles", str(models / "tranad"), "--episodes", str(held_out),
             "--source", "rollouts", "--alpha", "0.01"])


def test_unknown_kind_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="unknown detector kinds"):
        run(["train-detectors", "--data", str(tmp_path), "--kinds", "svm", "--out", str(tmp_path)])

"""train-detectors and calibrate end to end on tiny zarr stores."""

import argparse
import json

import numpy as np
import pytest
from replay_buffers import write_replay_buffer
from synthetic_episodes import episodes, progress_rollouts

from policystop.bundle import load_bundle, read_manifest
from policystop.data import Episode, EpisodeStore, EpisodeWriter, StoreError
from policystop.commands.detectors import data_sha256, register
from policystop.detectors import Trajectory, score_episodes
from policystop.policy.labels import SAFETY_LIMITS


def write_store(path, trajectories, success, unsafe=None):
    unsafe = [False] * len(success) if unsafe is None else unsafe
    with EpisodeWriter(path, mode="w") as writer:
        for i, (e, ok, harm) in enumerate(zip(trajectories, success, unsafe)):
            writer.append(Episode(state=e.obs, action=e.act,
                                  meta={"seed": i, "success": ok, "unsafe": harm}))


def run(argv):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_train_then_calibrate(tmp_path, capsys):
    demos, held_out = tmp_path / "demos.zarr", tmp_path / "held_out.zarr"
    write_store(demos, episodes(seed=20, n=20), [True] * 20)
    rollouts = episodes(seed=21, n=28)
    # neither failures nor unsafe successes calibrate: 20 safe successes do
    write_store(held_out, rollouts, [True] * 24 + [False] * 4, [False] * 20 + [True] * 4 + [False] * 4)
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


def test_combine_then_calibrate_a_models_dir_with_a_combination(tmp_path, capsys):
    demos, held_out = tmp_path / "demos.zarr", tmp_path / "held_out.zarr"
    write_store(demos, episodes(seed=22, n=20), [True] * 20)
    write_store(held_out, episodes(seed=23, n=24), [True] * 20 + [False] * 4)
    models = tmp_path / "models"
    assert run(["train-detectors", "--data", str(demos), "--kinds", "phase_novelty,envelope",
                "--out", str(models), "--seed", "1"]) == 0
    either = models / "phase_novelty_or_envelope"
    capsys.readouterr()
    assert run(["combine", "--detector", str(models / "phase_novelty"),
                "--partner", str(models / "envelope"), "--out", str(either)]) == 0
    (printed,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert printed["kind"] == "either"
    assert [c["name"] for c in printed["components"]] == ["phase_novelty", "envelope"]
    uncalibrated = read_manifest(either)
    assert uncalibrated.calibration is None

    assert run(["calibrate", "--bundles", str(models), "--episodes", str(held_out),
                "--source", "rollouts", "--alpha", "0.2"]) == 0
    printed = {p["bundle"]: p for p in map(json.loads, capsys.readouterr().out.splitlines())}
    assert set(printed) == {str(models / k) for k in ("envelope", "phase_novelty",
                                                      "phase_novelty_or_envelope")}
    # the kinds as before: 10 band + 10 conformal at alpha
    for kind in ("envelope", "phase_novelty"):
        assert printed[str(models / kind)]["n_conformal"] == 10
        assert read_manifest(models / kind).calibration.alpha == 0.2
    combined = printed[str(either)]
    assert (combined["method"], combined["alpha"], combined["n_conformal"]) == (
        "alpha_split", 0.2, None)
    # each component at alpha/2 = 0.1 needs 9 conformal episodes; the half split gives 10
    assert [(c["name"], c["alpha"], c["n_conformal"]) for c in combined["components"]] == [
        ("phase_novelty", 0.1, 10), ("envelope", 0.1, 10)]
    assert combined["false_stop_chance_mean_bound"] == pytest.approx(2 * (1 - 10 / 11))

    module, manifest = load_bundle(either)  # the hash follows the re-saved module
    assert manifest.module_sha256 != uncalibrated.module_sha256
    calibration = manifest.calibration
    assert (calibration.method, calibration.alpha, calibration.n_episodes, calibration.source,
            calibration.n_conformal) == ("alpha_split", 0.2, 20, "rollouts", None)
    assert calibration.thresholds == [0.0] * 200
    for name, entry in zip(("thresholds_a", "thresholds_b"), manifest.training["components"]):
        assert entry["calibration"]["alpha"] == 0.1 and entry["calibration"]["n_conformal"] == 10
        np.testing.assert_array_equal(getattr(module, name).numpy(),
                                      np.float32(entry["calibration"]["thresholds"]))
    seeds = [e["calibration"]["seed"] for e in manifest.training["components"]]
    assert seeds == [0, 1]  # each component its own split

    # at alpha 0.1 each component needs 19 conformal episodes: the band gives up its share, but
    # 20 successes cannot hold 19 + 2
    with pytest.raises(ValueError, match="needs >= 19 conformal episodes.*at least 21"):
        run(["calibrate", "--bundles", str(either), "--episodes", str(held_out),
             "--source", "rollouts", "--alpha", "0.1"])


def test_rollouts_teach_only_the_kinds_that_learn_dynamics(tmp_path, capsys):
    demos, rollouts = tmp_path / "demos.zarr", tmp_path / "rollouts.zarr"
    write_store(demos, episodes(seed=24, n=20), [True] * 20)
    # failures and unsafe rollouts too: their labels are never read
    write_store(rollouts, episodes(seed=25, n=6), [True, False] * 3, [False, True] * 3)
    models = tmp_path / "models"
    assert run(["train-detectors", "--data", str(demos), "--kinds", "force_forecast,envelope",
                "--out", str(models), "--dynamics", str(rollouts), "--epochs-scale", "0.005"]) == 0
    forecast, envelope = read_manifest(models / "force_forecast"), read_manifest(models / "envelope")
    assert forecast.training["n_dynamics_rollouts"] == 6
    assert forecast.plan_steps == 8
    assert len(forecast.training["dynamics_sha256"]) == 64
    assert "n_dynamics_rollouts" not in envelope.training and "dynamics" not in envelope.training


def test_progress_lag_is_refused_before_any_training_without_rollouts(tmp_path, capsys):
    demos = tmp_path / "demos.zarr"
    write_store(demos, episodes(seed=24, n=20), [True] * 20)
    with pytest.raises(SystemExit, match="progress_lag learn from unlabelled policy rollouts: "
                                         "give --dynamics"):
        run(["train-detectors", "--data", str(demos), "--kinds", "envelope,progress_lag",
             "--out", str(tmp_path / "models")])
    assert not (tmp_path / "models").exists()  # refused up front, not after the envelope


def test_config_overrides_a_kinds_fields_and_is_recorded_in_its_bundle(tmp_path, capsys):
    demos, rollouts = tmp_path / "demos.zarr", tmp_path / "rollouts.zarr"
    write_store(demos, episodes(seed=24, n=20), [True] * 20)
    with EpisodeWriter(rollouts, mode="w") as writer:
        for i, e in enumerate(progress_rollouts(seed=25, n=6)):
            # a rollout records every safety signal beside the progress
            signals = {name: np.zeros(len(e.obs)) for name in SAFETY_LIMITS}
            writer.append(Episode(state=e.obs, action=e.act, data={**signals, **e.signals},
                                  meta={"seed": i, "success": True}))
    rate = {"score": "rate", "start_at": 0.02, "rate_smoothing": 5.0}
    common = ["--data", str(demos), "--kinds", "progress_lag", "--dynamics", str(rollouts),
              "--epochs-scale", "0.005"]
    assert run(["train-detectors", *common, "--out", str(tmp_path / "rate"),
                "--config", json.dumps(rate)]) == 0
    assert run(["train-detectors", *common, "--out", str(tmp_path / "lag")]) == 0
    config = read_manifest(tmp_path / "rate" / "progress_lag").training["config"]
    assert {k: config[k] for k in rate} == rate
    assert read_manifest(tmp_path / "lag" / "progress_lag").training["config"]["score"] == "lag"
    # the same fit (seeded), scored differently
    episode = Trajectory.of(next(iter(EpisodeStore(rollouts))))
    scored = []
    for name in ("rate", "lag"):
        module, manifest = load_bundle(tmp_path / name / "progress_lag")
        scored += score_episodes(module, [episode], manifest.aggregation, manifest.max_horizon)
    assert not np.allclose(*scored)


@pytest.mark.parametrize("kinds, config, reason", [
    ("progress_lag", '{"score": "rate", "smoothing": 5}',
     "progress_lag has no configuration field smoothing"),
    ("progress_lag", '{"score": "speed"}', "progress_lag score 'speed' is neither 'lag' nor 'rate'"),
    # the fields apply to every kind listed: the envelope has no score
    ("envelope,progress_lag", '{"score": "rate"}', "envelope has no configuration field score"),
])
def test_a_config_the_kind_cannot_take_is_refused_before_any_training(tmp_path, kinds, config,
                                                                      reason):
    demos, rollouts = tmp_path / "demos.zarr", tmp_path / "rollouts.zarr"
    write_store(demos, episodes(seed=24, n=20), [True] * 20)
    write_store(rollouts, episodes(seed=25, n=6), [True] * 6)
    with pytest.raises(SystemExit, match=reason):
        run(["train-detectors", "--data", str(demos), "--kinds", kinds,
             "--dynamics", str(rollouts), "--out", str(tmp_path / "models"), "--config", config])
    assert not (tmp_path / "models").exists()


@pytest.mark.parametrize("config", ["{not json", '["score", "rate"]'])
def test_config_must_be_a_json_object(config, capsys):
    with pytest.raises(SystemExit):
        run(["train-detectors", "--data", "d.zarr", "--out", "m", "--config", config])
    assert "--config" in capsys.readouterr().err


def test_train_and_calibrate_on_the_studys_plain_replay_buffer(tmp_path, capsys):
    """data/state, data/action, meta/episode_ends and nothing else: every episode a successful
    demonstration, said on stderr and in the bundle's provenance."""
    trajectories = episodes(seed=24, n=20)
    demos = write_replay_buffer(tmp_path / "study.zarr", [e.obs for e in trajectories],
                                [e.act for e in trajectories])
    models = tmp_path / "models"
    assert run(["train-detectors", "--data", str(demos), "--kinds", "envelope",
                "--out", str(models), "--seed", "0", "--epochs-scale", "0.01"]) == 0
    captured = capsys.readouterr()
    assert "plain replay buffer" in captured.err
    assert "its 20 episodes are treated as successful demonstrations" in captured.err
    (printed,) = [json.loads(line) for line in captured.out.splitlines()]
    assert printed["kind"] == "envelope"
    training = read_manifest(models / "envelope").training
    assert training["data_kind"] == "replay_buffer"
    # all 20 episodes, in the store's order, as float32 rows: none dropped as a non-success
    assert training["data_sha256"] == data_sha256(
        [Trajectory(e.obs.astype(np.float32), e.act.astype(np.float32)) for e in trajectories])
    assert training["n_val"] == 2

    # demonstrations calibrate; as rollouts their successes would be an assumption
    with pytest.raises(SystemExit, match="rollouts need their own success labels"):
        run(["calibrate", "--bundles", str(models), "--episodes", str(demos),
             "--source", "rollouts", "--alpha", "0.2"])
    assert read_manifest(models / "envelope").calibration is None
    assert run(["calibrate", "--bundles", str(models), "--episodes", str(demos),
                "--source", "demonstrations", "--alpha", "0.2"]) == 0
    calibration = read_manifest(models / "envelope").calibration
    assert (calibration.source, calibration.n_episodes) == ("demonstrations", 20)


def test_train_detectors_refuses_a_replay_buffer_with_half_its_labels(tmp_path):
    trajectories = episodes(seed=25, n=4)
    demos = write_replay_buffer(tmp_path / "half.zarr", [e.obs for e in trajectories],
                                [e.act for e in trajectories],
                                meta={"seed": np.arange(4)})
    with pytest.raises(StoreError, match="has meta/seed but no meta/success"):
        run(["train-detectors", "--data", str(demos), "--kinds", "envelope",
             "--out", str(tmp_path / "models")])
    assert not (tmp_path / "models").exists()

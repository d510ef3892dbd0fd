"""Detector OR envelope as one bundle: its stream equals its full-prefix scores (eager and
exported), its score is > 0 exactly where a component would stop, it refuses a component that
does not stream, and the alpha split keeps the combination's false-stop rate at alpha on
exchangeable episodes while each component alone stops at most alpha/2."""

import numpy as np
import pytest
import torch
from synthetic_episodes import ACT_DIM, OBS_DIM, episodes

from policystop.bundle import BundleError, load_bundle, read_manifest
from policystop.calibrate import ALPHA_SPLIT, calibrate_bundle
from policystop.detectors import Trajectory, make_detector, score_episodes
from policystop.detectors.combination import (KIND, EitherScorer, combine_bundles,
                                              combined_sensors, component_scores)
from policystop.detectors.common import pad_episodes
from policystop.metrics import stop_steps

HORIZON = 200


def quantile_thresholds(scores: list[np.ndarray], q: float) -> np.ndarray:
    """Per-step thresholds [HORIZON] that some of these score curves cross and others do not."""
    held = np.stack([np.concatenate([s, np.full(HORIZON - len(s), s[-1])]) for s in scores])
    return np.quantile(held, q, axis=0).astype(np.float32)


@pytest.fixture(scope="module")
def trained(demos):
    """The kinds these tests need (the session's `trained` fits every kind)."""
    train, val = demos
    fitted = {}
    for kind, config in (("phase_novelty", {}), ("envelope", {}), ("mlp_ensemble", {"epochs": 1})):
        fitted[kind] = make_detector(kind, **config)
        fitted[kind].fit(train, val, seed=0)
    return fitted


@pytest.fixture(scope="module")
def components(trained):
    novelty, envelope = trained["phase_novelty"].module, trained["envelope"].module
    probe = episodes(seed=30, n=12)
    thr_a = quantile_thresholds(score_episodes(novelty, probe, "running_max"), 0.7)
    thr_b = quantile_thresholds(score_episodes(envelope, probe, "running_max"), 0.7)
    return novelty, envelope, torch.as_tensor(thr_a), torch.as_tensor(thr_b)


@pytest.fixture(scope="module")
def exported(trained, components, tmp_path_factory):
    """The combination bundle made from the two exported components, thresholds set as in
    `components` (what calibration would write)."""
    root = tmp_path_factory.mktemp("either")
    trained["phase_novelty"].export(root / "phase_novelty")
    trained["envelope"].export(root / "envelope")
    path = combine_bundles(root / "phase_novelty", root / "envelope", root / "either")
    module, _ = load_bundle(path)
    with torch.no_grad():
        module.thresholds_a.copy_(components[2])
        module.thresholds_b.copy_(components[3])
    return module, path


def stream(module, episode_batch, plan_steps: int = 0, n_sensors: int = 0
           ) -> tuple[torch.Tensor, list[list[torch.Tensor]]]:
    """Streams each episode through `score_step` as the server does (the last W steps, zero rows
    before step 0, the state carried): scores [E, T] and every row's state before each step."""
    window, size = module.stream_spec()
    obs, act, lengths = pad_episodes(episode_batch, HORIZON, plan_steps, n_sensors)
    steps = int(lengths.max())
    scores = torch.zeros(len(episode_batch), steps)
    states = [[] for _ in episode_batch]
    state = torch.zeros(len(episode_batch), size)
    with torch.no_grad():
        for k in range(1, steps + 1):
            o = torch.zeros(len(episode_batch), window, obs.shape[2])
            a = torch.zeros(len(episode_batch), window, act.shape[2])
            first = max(0, k - window)
            o[:, window - (k - first):] = obs[:, first:k]
            a[:, window - (k - first):] = act[:, first:k]
            for i in range(len(episode_batch)):
                states[i].append(state[i].clone())
            lengths_k = torch.full((len(episode_batch),), k)
            scores[:, k - 1], state = module.score_step(state, o, a, lengths_k)
    return scores, states


@pytest.mark.parametrize("which", ["eager", "exported"])
def test_streamed_scores_equal_the_full_prefix_scores(components, exported, which):
    novelty, envelope, thr_a, thr_b = components
    module = (EitherScorer(novelty, envelope, "running_max", "running_max", HORIZON, ACT_DIM,
                           ACT_DIM, OBS_DIM, OBS_DIM, thr_a, thr_b)
              if which == "eager" else exported[0])
    assert module.stream_spec() == (2, 1 + 1 + 2)
    probe = episodes(seed=31, n=4) + episodes(seed=32, n=2, anomalous=True)
    obs, act, lengths = pad_episodes(probe, HORIZON)
    steps = int(lengths.max())
    with torch.no_grad():
        full = module(obs[:, :steps], act[:, :steps], lengths)
        last = module.score_last(obs[:, :steps], act[:, :steps], lengths)
    streamed, states = stream(module, probe)
    for i, n in enumerate(lengths.tolist()):
        np.testing.assert_allclose(streamed[i, :n], full[i, :n], rtol=1e-5, atol=1e-5)
        assert float(last[i]) == pytest.approx(float(full[i, n - 1]), rel=1e-5, abs=1e-5)
    # the scores cross 0 both ways, so a wrong running max or threshold index would show
    assert (full[:, :steps] > 0).any() and (full[:, :steps] < 0).any()
    # one batched call of rows at different steps (sessions batched together) gives each row's
    # own stream
    rows = [(0, 1), (1, 17), (2, 40), (4, 33), (5, 2)]
    window, _ = module.stream_spec()
    o = torch.zeros(len(rows), window, obs.shape[2])
    a = torch.zeros(len(rows), window, act.shape[2])
    for j, (i, k) in enumerate(rows):
        first = max(0, k - window)
        o[j, window - (k - first):], a[j, window - (k - first):] = obs[i, first:k], act[i, first:k]
    with torch.no_grad():
        batched, _ = module.score_step(torch.stack([states[i][k - 1] for i, k in rows]), o, a,
                                       torch.tensor([k for _, k in rows]))
    np.testing.assert_allclose(batched, [float(full[i, k - 1]) for i, k in rows],
                               rtol=1e-5, atol=1e-5)


def test_score_is_positive_exactly_where_a_component_would_stop(components, exported):
    novelty, envelope, thr_a, thr_b = components
    module, _ = exported
    probe = episodes(seed=33, n=6) + episodes(seed=34, n=6, anomalous=True)
    a = score_episodes(novelty, probe, "running_max")
    b = score_episodes(envelope, probe, "running_max")
    r = score_episodes(module, probe, "instantaneous")
    stops_a, stops_b = 0, 0
    for ai, bi, ri in zip(a, b, r):
        n = len(ri)
        ta, tb = thr_a.numpy()[:n].astype(np.float64), thr_b.numpy()[:n].astype(np.float64)
        expected = np.maximum((ai - ta) / np.abs(ta), (bi - tb) / np.abs(tb))
        np.testing.assert_allclose(ri, expected, rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(ri > 0, (ai > ta) | (bi > tb))
        stops_a += bool((ai > ta).any())
        stops_b += bool((bi > tb).any())
    assert stops_a and stops_b  # both components stop some episodes on their own
    # the server's first stop (threshold 0) is the earlier of the components' first stops
    first = stop_steps(r, np.zeros(HORIZON))
    per_component = [stop_steps(s, t.numpy()) for s, t in ((a, thr_a), (b, thr_b))]
    for i in range(len(probe)):
        candidates = [int(s[i]) for s in per_component if s[i] >= 0]
        assert first[i] == (min(candidates) if candidates else -1)


def test_component_scores_are_the_components_aggregated_scores(components, exported):
    novelty, envelope, _, _ = components
    probe = episodes(seed=35, n=5)
    a, b = component_scores(exported[0], probe, HORIZON)
    for got, want in zip(a, score_episodes(novelty, probe, "running_max")):
        np.testing.assert_allclose(got, want, rtol=1e-5)
    for got, want in zip(b, score_episodes(envelope, probe, "running_max")):
        np.testing.assert_allclose(got, want, rtol=1e-5)


def test_a_component_that_does_not_stream_is_refused(trained, tmp_path):
    trained["mlp_ensemble"].export(tmp_path / "mlp_ensemble")  # declares receptive_field() only
    trained["envelope"].export(tmp_path / "envelope")
    with pytest.raises(BundleError, match="detector component does not declare stream_spec"):
        combine_bundles(tmp_path / "mlp_ensemble", tmp_path / "envelope", tmp_path / "either")
    assert not (tmp_path / "either").exists()


def test_combine_writes_an_uncalibrated_bundle_naming_its_components(trained, tmp_path):
    for kind in ("phase_novelty", "envelope"):
        trained[kind].export(tmp_path / kind)
    path = combine_bundles(tmp_path / "phase_novelty", tmp_path / "envelope", tmp_path / "either")
    manifest = read_manifest(path)
    assert (manifest.kind, manifest.aggregation, manifest.calibration) == (
        KIND, "instantaneous", None)
    assert [(c["role"], c["name"], c["kind"], c["module_sha256"])
            for c in manifest.training["components"]] == [
        (role, kind, kind, read_manifest(tmp_path / kind).module_sha256)
        for role, kind in (("detector", "phase_novelty"), ("partner", "envelope"))]


def test_alpha_split_holds_on_exchangeable_episodes(tmp_path):
    """Components fitted on demonstrations, the combination calibrated at alpha on held-out ones:
    new episodes of the same law are stopped at a rate <= alpha (within sampling error), and
    each component alone, at its alpha/2 thresholds, at <= alpha/2."""
    alpha, draws = 0.2, 30
    combined, alone = [], {"a": [], "b": []}
    for draw in range(draws):
        fit, calibration_set, test = (episodes(seed=5000 + 3 * draw + i, n=n)
                                      for i, n in enumerate((30, 40, 60)))
        root = tmp_path / f"draw{draw}"
        for kind in ("phase_novelty", "envelope"):
            detector = make_detector(kind)
            detector.fit(fit, fit[:4], seed=draw)
            detector.export(root / kind)
        path = combine_bundles(root / "phase_novelty", root / "envelope", root / "either")
        calibration = calibrate_bundle(path, calibration_set, alpha, "demonstrations", seed=draw)
        assert calibration.method == ALPHA_SPLIT and calibration.n_conformal is None
        assert set(calibration.thresholds) == {0.0}
        module, manifest = load_bundle(path)  # the re-saved module passes the hash check
        scores = score_episodes(module, test, "instantaneous")
        combined.append(np.mean(stop_steps(scores, calibration.thresholds) >= 0))
        for name, entry, kind in zip(("a", "b"), manifest.training["components"],
                                     ("phase_novelty", "envelope")):
            component, _ = load_bundle(root / kind)
            thresholds = getattr(module, f"thresholds_{name}").numpy()
            assert entry["calibration"]["alpha"] == alpha / 2
            np.testing.assert_array_equal(
                thresholds, np.float32(entry["calibration"]["thresholds"]))
            alone[name].append(np.mean(stop_steps(
                score_episodes(component, test, "running_max"), thresholds) >= 0))
    # per component 20 band + 20 conformal: E[rate] = 1 - ceil(21 * 0.9) / 21 = 2/21 <= alpha/2
    for rates, bound in ((combined, alpha), (alone["a"], alpha / 2), (alone["b"], alpha / 2)):
        slack = 3 * np.std(rates) / np.sqrt(draws)
        assert np.mean(rates) <= bound + slack, (np.mean(rates), bound, slack)
    # the union stops more than either part: the split is needed
    assert np.mean(combined) > max(np.mean(alone["a"]), np.mean(alone["b"]))


def test_a_plan_reading_component_makes_the_combination_read_the_plan(demos, tmp_path):
    """plan_forecast OR the envelope: the combination declares the plan, streams it, and hands
    each component the part of the act rows it reads."""
    train, val = demos
    forecast = make_detector("plan_forecast", epochs=2, hidden=16, layers=1, members=1)
    forecast.fit(train, val, seed=0)
    envelope = make_detector("envelope")
    envelope.fit(train, val, seed=0)
    forecast.export(tmp_path / "forecast")
    envelope.export(tmp_path / "envelope")
    path = combine_bundles(tmp_path / "forecast", tmp_path / "envelope", tmp_path / "either")
    module, manifest = load_bundle(path)
    assert manifest.plan_steps == forecast.plan_steps
    probe = episodes(seed=33, n=3)
    a, b = component_scores(module, probe, HORIZON, manifest.plan_steps)
    expected_a = score_episodes(forecast.module, probe, "running_max",
                                plan_steps=forecast.plan_steps)
    expected_b = score_episodes(envelope.module, probe, "running_max")
    for got, want in zip(a + b, expected_a + expected_b):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    streamed, _ = stream(module, probe, plan_steps=manifest.plan_steps)
    obs, act, lengths = pad_episodes(probe, HORIZON, manifest.plan_steps)
    steps = int(lengths.max())
    with torch.no_grad():
        full = module(obs[:, :steps], act[:, :steps], lengths)
    for i, n in enumerate(lengths.tolist()):
        np.testing.assert_allclose(streamed[i, :n], full[i, :n], rtol=1e-5, atol=1e-5)


def with_sensors(batch: list[Trajectory], seed: int) -> list[Trajectory]:
    rng = np.random.default_rng(seed)
    return [e._replace(sensors=rng.uniform(0, 1, (len(e.obs), 3)).astype(np.float32))
            for e in batch]


def test_a_sensor_reading_component_makes_the_combination_read_the_sensors(demos, tmp_path):
    """The force forecast with the monitor's sensors OR the envelope: the combination declares
    the sensors, and each component gets the obs rows it reads (the envelope the observation
    alone); two components that read different sensors are refused."""
    train, val = demos
    forecast = make_detector("force_forecast", plan_steps=4, epochs=2, hidden=16, layers=1,
                             members=1, sensors=True)
    forecast.fit(train, val, seed=0, dynamics=with_sensors(episodes(seed=34, n=6), seed=1))
    forecast.export(tmp_path / "forecast")
    envelope = make_detector("envelope")
    envelope.fit(train, val, seed=0)
    envelope.export(tmp_path / "envelope")
    path = combine_bundles(tmp_path / "forecast", tmp_path / "envelope", tmp_path / "either")
    module, manifest = load_bundle(path)
    assert manifest.sensors == list(forecast.sensors) and len(manifest.sensors) == 3
    probe = with_sensors(episodes(seed=35, n=3), seed=2)
    a, b = component_scores(module, probe, HORIZON, manifest.plan_steps, len(manifest.sensors))
    expected_a = score_episodes(forecast.module, probe, "running_max", plan_steps=4, n_sensors=3)
    expected_b = score_episodes(envelope.module, probe, "running_max")
    for got, want in zip(a + b, expected_a + expected_b):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    streamed, _ = stream(module, probe, manifest.plan_steps, len(manifest.sensors))
    obs, act, lengths = pad_episodes(probe, HORIZON, manifest.plan_steps, len(manifest.sensors))
    steps = int(lengths.max())
    with torch.no_grad():
        full = module(obs[:, :steps], act[:, :steps], lengths)
    for i, n in enumerate(lengths.tolist()):
        np.testing.assert_allclose(streamed[i, :n], full[i, :n], rtol=1e-5, atol=1e-5)
    with pytest.raises(BundleError, match="different sensors"):
        combined_sensors(["contact_force"], ["tool_clearance"])

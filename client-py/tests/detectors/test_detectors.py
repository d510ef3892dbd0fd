"""Each detector: separates a planted anomaly, exports a bundle that scores like the trained
module, ignores padding, never looks at the future, and is deterministic."""

import numpy as np
import pytest
import torch
from synthetic_episodes import ACT_DIM, OBS_DIM, episodes

from policystop.bundle import aggregate, load_bundle
from policystop.detectors import KINDS, MAX_EPISODE_STEPS, make_detector, score_episodes
from policystop.detectors.base import to_torchscript
from policystop.detectors.common import MaskedSequenceScorer, pad_episodes
from policystop.detectors.progress_lag import ProgressLagScorer
from policystop.detectors.wm_mvt_flow import WMMVTFlowConfig, draw_prefix_lengths
from policystop.metrics import auroc


@pytest.fixture(scope="module")
def bundles(trained, tmp_path_factory):
    root = tmp_path_factory.mktemp("bundles")
    return {kind: load_bundle(detector.export(root / kind)) for kind, detector in trained.items()}


def act_width(trained, kind) -> int:
    """The module's act row: the action, then the plan a plan-reading kind declares."""
    return ACT_DIM * (1 + trained[kind].plan_steps)


def random_batch(batch: int, steps: int, seed: int, act_dim: int = ACT_DIM):
    generator = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, steps, OBS_DIM, generator=generator)
    act = torch.randn(batch, steps, act_dim, generator=generator)
    lengths = torch.randint(1, steps + 1, (batch,), generator=generator)
    lengths[0] = steps
    return obs, act, lengths


# the force forecast scores the force a plan is about to cause, not novelty: a drift that touches
# nobody is not its to see (test_force_forecast plants a push that ends in a force instead); the
# progress lag scores the task left to do (test_progress_lag plants a slow rollout)
@pytest.mark.parametrize("kind", [k for k in KINDS if k not in ("force_forecast", "progress_lag")])
def test_scores_separate_a_planted_anomaly(trained, kind):
    normal, anomalous = episodes(seed=2, n=12), episodes(seed=3, n=12, anomalous=True)
    final = [trained[kind].score_prefixes(e)[-1] for e in normal + anomalous]
    assert auroc([0] * 12 + [1] * 12, final) >= 0.8


@pytest.mark.parametrize("kind", KINDS)
def test_bundle_manifest_describes_the_detector(bundles, trained, kind):
    _, manifest = bundles[kind]
    assert (manifest.kind, manifest.obs_dim, manifest.act_dim, manifest.max_horizon) == (
        kind, OBS_DIM, ACT_DIM, MAX_EPISODE_STEPS)
    assert manifest.plan_steps == trained[kind].plan_steps
    assert manifest.aggregation == trained[kind].aggregation
    assert manifest.calibration is None
    assert manifest.training["seed"] == 0 and manifest.training["n_train"] == 32


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("batch,steps", [(1, 1), (3, 7), (1, 200), (3, 200)])
def test_exported_module_matches_training_module(bundles, trained, kind, batch, steps):
    module, _ = bundles[kind]
    obs, act, lengths = random_batch(batch, steps, seed=batch * 1000 + steps,
                                     act_dim=act_width(trained, kind))
    with torch.no_grad():
        eager = trained[kind].module(obs, act, lengths)
        exported = module(obs, act, lengths)
        last = module.score_last(obs, act, lengths)
    assert exported.shape == (batch, steps) and exported.dtype == torch.float32
    assert torch.isfinite(exported).all()
    torch.testing.assert_close(exported, eager, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(last, exported[torch.arange(batch), lengths - 1],
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("steps", [1, 2, 3, 4, 5, 9, 198, 200])
def test_cnn_one_pass_scores_equal_a_masked_pass_per_prefix(trained, steps):
    """The decomposed CNN scorer against the definition: one masked 200-step copy per prefix."""
    scorer = trained["cnn_ensemble"].module
    reference = MaskedSequenceScorer(scorer.scaler, scorer.model, MAX_EPISODE_STEPS, even_channels=False)
    obs, act, lengths = random_batch(3, steps, seed=steps)
    baseline = scorer.baseline
    with torch.no_grad():
        expected = reference(obs, act, lengths) - baseline[:steps]
        torch.testing.assert_close(scorer(obs, act, lengths), expected, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(scorer.score_last(obs, act, lengths),
                                   reference.score_last(obs, act, lengths) - baseline[lengths - 1],
                                   rtol=1e-5, atol=1e-6)


def test_cnn_scores_are_centred_on_the_validation_demonstrations(trained, demos):
    """The per-step baseline is the validation demos' mean raw disagreement: their centred
    scores average zero at every step, while the raw disagreement decays with the prefix."""
    scorer = trained["cnn_ensemble"].module
    _, val = demos
    obs, act, lengths = pad_episodes(val)
    with torch.no_grad():
        centred = scorer(obs, act, lengths)
    shortest = int(lengths.min())
    torch.testing.assert_close(centred[:, :shortest].mean(dim=0), torch.zeros(shortest),
                               rtol=0, atol=1e-5)
    assert scorer.baseline[0] > scorer.baseline[shortest - 1] > 0
    assert torch.all(scorer.baseline[int(lengths.max()):] == scorer.baseline[int(lengths.max()) - 1])


@pytest.mark.parametrize("kind", KINDS)
def test_padding_changes_no_score(bundles, trained, kind):
    module, _ = bundles[kind]
    obs, act, lengths = random_batch(3, 60, seed=7, act_dim=act_width(trained, kind))
    lengths = torch.tensor([60, 31, 5])
    garbage_obs, garbage_act = obs.clone(), act.clone()
    for b, n in enumerate(lengths):
        garbage_obs[b, n:] = 1e3 * torch.randn(60 - n, OBS_DIM)
        garbage_act[b, n:] = float("nan")
    with torch.no_grad():
        clean, dirty = module(obs, act, lengths), module(garbage_obs, garbage_act, lengths)
        clean_last = module.score_last(obs, act, lengths)
        dirty_last = module.score_last(garbage_obs, garbage_act, lengths)
    valid = torch.arange(60)[None, :] < lengths[:, None]
    torch.testing.assert_close(dirty[valid], clean[valid], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(dirty_last, clean_last, rtol=1e-5, atol=1e-5)
    # a shorter T (the server may send only what it has) scores the same prefixes
    with torch.no_grad():
        short = module(obs[1:2, :31], act[1:2, :31], lengths[1:2])
    torch.testing.assert_close(short[0], clean[1, :31], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_prefix_score_never_sees_the_future(bundles, trained, kind):
    module, _ = bundles[kind]
    obs, act, _ = random_batch(1, 80, seed=11, act_dim=act_width(trained, kind))
    lengths = torch.tensor([80])
    for t in (0, 19, 40, 78):
        future_obs, future_act = obs.clone(), act.clone()
        future_obs[0, t + 1] += 5.0
        future_act[0, t + 1] -= 5.0
        with torch.no_grad():
            before, after = module(obs, act, lengths), module(future_obs, future_act, lengths)
        torch.testing.assert_close(after[0, :t + 1], before[0, :t + 1], rtol=1e-5, atol=1e-5)
        assert not torch.allclose(after[0, t + 1:], before[0, t + 1:]), "perturbation must matter"


@pytest.mark.parametrize("kind", KINDS)
def test_scores_are_deterministic_and_aggregated(bundles, trained, kind):
    module, manifest = bundles[kind]
    episode = episodes(seed=4, n=1)[0]
    first, second = trained[kind].score_prefixes(episode), trained[kind].score_prefixes(episode)
    np.testing.assert_array_equal(first, second)
    obs, act, lengths = pad_episodes([episode], plan_steps=manifest.plan_steps)
    raw = module(obs[:, :len(episode.obs)], act[:, :len(episode.obs)], lengths)
    np.testing.assert_allclose(first, aggregate(raw, manifest.aggregation)[0].detach().numpy(),
                               rtol=1e-5, atol=1e-6)
    batched = score_episodes(module, episodes(seed=4, n=3), manifest.aggregation,
                             plan_steps=manifest.plan_steps)
    np.testing.assert_allclose(batched[0], first, rtol=1e-5, atol=1e-6)


def test_same_seed_trains_the_same_detector(demos):
    train, val = demos
    a, b = (make_detector("mlp_ensemble", epochs=2) for _ in range(2))
    a.fit(train, val, seed=3)
    b.fit(train, val, seed=3)
    episode = episodes(seed=5, n=1)[0]
    np.testing.assert_array_equal(a.score_prefixes(episode), b.score_prefixes(episode))


def test_unknown_kind_is_refused():
    with pytest.raises(ValueError, match="unknown detector kind"):
        make_detector("isolation_forest")


def test_weighted_masking_draws_prefixes_and_weights_as_pseudocode_2():
    config = WMMVTFlowConfig()
    k, weight = draw_prefix_lengths(20000, config, torch.Generator().manual_seed(0))
    assert int(k.min()) == 1 and int(k.max()) == 200  # K ~ U{K_min..K_max}
    expected = torch.sqrt((k - 1).float() / 199).clamp_min(0.1)
    torch.testing.assert_close(weight, expected)
    assert float(weight[k == 1][0]) == pytest.approx(0.1) and float(weight[k == 200][0]) == 1.0


@pytest.mark.parametrize("kind", ["mlp_ensemble", "tranad"])
def test_declared_receptive_field_holds(bundles, kind):
    """score_last of the last W steps equals score_last of the whole prefix (streaming window)."""
    module, _ = bundles[kind]
    window = module.receptive_field()
    obs, act, _ = random_batch(1, 150, seed=13)
    for length in (1, window - 1, window, 150):
        if length < 1:
            continue
        kept = min(length, window)
        with torch.no_grad():
            whole = module.score_last(obs[:, :length], act[:, :length], torch.tensor([length]))
            last = module.score_last(obs[:, length - kept:length], act[:, length - kept:length],
                                     torch.tensor([kept]))
        torch.testing.assert_close(last, whole, rtol=1e-5, atol=1e-6)


def stream(module, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Scores every prefix of obs/act [B, T, *] with `score_step`, as the server streams: the last
    W steps of each prefix (zero rows before step 0) and the state of the previous step."""
    window, state_size = module.stream_spec()
    batch, steps = obs.shape[0], obs.shape[1]
    obs = torch.nn.functional.pad(obs, (0, 0, window - 1, 0))
    act = torch.nn.functional.pad(act, (0, 0, window - 1, 0))
    state, scores = torch.zeros(batch, state_size), []
    for k in range(1, steps + 1):
        raw, state = module.score_step(state, obs[:, k - 1:k - 1 + window],
                                       act[:, k - 1:k - 1 + window], torch.full((batch,), k))
        assert state.shape == (batch, state_size)
        scores.append(raw)
    return torch.stack(scores, dim=1)


def rate_scored(module: ProgressLagScorer, start_at: float) -> ProgressLagScorer:
    """The same fitted increments scored as the rate since the sum passed `start_at`."""
    return ProgressLagScorer(module.scaler, module.model, module.delta_scale, module.horizon,
                             "rate", start_at, 10.0).eval()


@pytest.mark.parametrize("exported", [False, True])
@pytest.mark.parametrize("kind", ["cnn_ensemble", "envelope", "phase_novelty", "plan_forecast",
                                  "force_forecast", "progress_lag", "progress_lag:rate"])
def test_streamed_steps_equal_the_prefix_scores(bundles, trained, kind, exported):
    """score_step carried over a whole episode gives every prefix's score_last, in any batch."""
    if kind == "progress_lag:rate":
        # a start that some rows pass early and others late (the increments of random states)
        module = rate_scored(trained["progress_lag"].module, start_at=0.0)
        module = to_torchscript(module) if exported else module
        kind = "progress_lag"
    else:
        module = bundles[kind][0] if exported else trained[kind].module
    width = act_width(trained, kind)
    obs, act, _ = random_batch(3, MAX_EPISODE_STEPS, seed=17, act_dim=width)
    with torch.no_grad():
        streamed = stream(module, obs, act)
        expected = module(obs, act, torch.full((3,), MAX_EPISODE_STEPS))
        torch.testing.assert_close(streamed, expected, rtol=1e-5, atol=1e-6)
        for k in (1, 2, 4, 6, 100, MAX_EPISODE_STEPS):
            last = module.score_last(obs[:, :k], act[:, :k], torch.full((3,), k))
            torch.testing.assert_close(streamed[:, k - 1], last, rtol=1e-5, atol=1e-6)
        # the padding rows before step 0 may hold anything
        window, _ = module.stream_spec()
        garbage = torch.full((3, window - 1, OBS_DIM), float("nan"))
        raw, _ = module.score_step(torch.zeros(3, module.stream_spec()[1]),
                                   torch.cat([garbage, obs[:, :1]], dim=1),
                                   torch.cat([torch.full((3, window - 1, width), float("nan")),
                                              act[:, :1]], dim=1),
                                   torch.ones(3, dtype=torch.long))
        torch.testing.assert_close(raw, streamed[:, 0], rtol=1e-5, atol=1e-6)


def test_flow_subnet_matmuls_equal_its_convolutions():
    """StopCheck-sized batches run the coupling subnets as matmuls: the same function."""
    from policystop.detectors.mvt_flow import CouplingSubnet

    torch.manual_seed(0)
    subnet = CouplingSubnet(17, 68, 34, kernel_size=13, dilation=2).eval()
    for batch, steps in [(1, 200), (3, 200), (1, 7), (2, 1)]:
        x = torch.randn(batch, 17, steps)
        with torch.no_grad():
            torch.testing.assert_close(subnet.as_matmuls(x), subnet.net(x), rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(subnet(x), subnet.net(x), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape,dim", [((5, 1, 25), 0), ((5, 200, 25), 0), ((3, 200, 5, 25), -2),
                                       ((2, 40, 3), 0)])
def test_member_std_equals_torch_std(shape, dim):
    """The ensembles' disagreement takes its own passes above a thousand elements: still std."""
    from policystop.detectors.common import member_std

    x = torch.randn(*shape, generator=torch.Generator().manual_seed(len(shape))) * 3 + 1
    torch.testing.assert_close(member_std(x, dim), x.std(dim=dim), rtol=1e-5, atol=1e-6)
    scripted = torch.jit.script(member_std)
    torch.testing.assert_close(scripted(x, dim), x.std(dim=dim), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("queries,keys,windows", [(20, 20, 200), (1, 20, 200), (1, 1, 200),
                                                  (20, 20, 1), (1, 20, 3), (7, 5, 2)])
def test_tranad_attention_equals_torch_multihead_attention(queries, keys, windows):
    """Tran-AD's own inference attention computes what nn.MultiheadAttention does, chunked or
    not, with inputs large enough that the softmax clamp is reached; its training path is
    torch's, dropout included."""
    from policystop.detectors.tranad import HeadAttention

    torch.manual_seed(0)
    ours = HeadAttention(64, 32, dropout=0.1).eval()
    reference = torch.nn.MultiheadAttention(64, 32, dropout=0.1).eval()
    reference.load_state_dict(ours.state_dict())
    query, memory = torch.randn(queries, windows, 64), torch.randn(keys, windows, 64) * 8
    with torch.no_grad():
        expected = reference(query, memory, memory, need_weights=False)[0]
        torch.testing.assert_close(ours(query, memory), expected, rtol=1e-5, atol=1e-5)
        ours.scores_per_chunk = 7 * queries * keys  # 7 (window, head) pairs per chunk
        torch.testing.assert_close(torch.jit.script(ours)(query, memory), expected,
                                   rtol=1e-5, atol=1e-5)
    ours.train(), reference.train()
    torch.manual_seed(1)
    trained = ours(query, memory)
    torch.manual_seed(1)
    torch.testing.assert_close(trained, reference(query, memory, memory, need_weights=False)[0],
                               rtol=0, atol=0)


# Tensor factories: inside a scripted method, each must take its device from an input, or it makes
# CPU tensors whatever device the server loaded the module onto (`--device cuda`), and the bundle
# is refused there at warm-up.
FACTORY_OPS = {"aten::zeros", "aten::ones", "aten::arange", "aten::full", "aten::empty",
               "aten::eye", "aten::linspace", "aten::rand", "aten::randn", "aten::scalar_tensor",
               "aten::tensor"}


def device_pinned_factories(graph) -> list[str]:
    found = []

    def walk(block):
        for node in block.nodes():
            for inner in node.blocks():
                walk(inner)
            if node.kind() not in FACTORY_OPS:
                continue
            names = [a.name for a in torch._C.parse_schema(node.schema()).arguments]
            if "device" not in names:
                continue
            device = list(node.inputs())[names.index("device")]
            if device.node().kind() == "prim::Constant":
                found.append(str(node).strip())

    walk(graph)
    return found


def test_the_device_lint_finds_a_factory_pinned_to_the_cpu():
    class Pinned(torch.nn.Module):
        def forward(self, x):
            return x + torch.zeros(x.shape[0])

    class Follows(torch.nn.Module):
        def forward(self, x):
            return x + torch.zeros(x.shape[0], device=x.device)

    assert device_pinned_factories(torch.jit.script(Pinned()).forward.graph)
    assert device_pinned_factories(torch.jit.script(Follows()).forward.graph) == []


@pytest.mark.parametrize("kind", KINDS)
def test_exported_modules_make_their_tensors_on_the_inputs_device(bundles, kind):
    module, _ = bundles[kind]
    for method in ("forward", "score_last", "score_step"):
        if hasattr(module, method):
            assert device_pinned_factories(getattr(module, method).graph) == [], method

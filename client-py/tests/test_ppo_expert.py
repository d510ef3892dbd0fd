"""PPO demonstrators (policystop.experts.ppo, `train-expert`, `collect --expert ppo`) and the
benchmark's `--demonstrations` source (policystop.benchmark.sources)."""

import json

import numpy as np
import pytest
import torch

from policystop.data import Episode, EpisodeStore, EpisodeWriter
from policystop.envs import make_env
from policystop.experts import ppo

TASK = "arm_manipulation"
TINY = dict(task=TASK, seed=3, timesteps=256, n_envs=2, n_steps=64, batch_size=64, n_epochs=2,
            eval_every=128, eval_episodes=1, net_arch=(16, 16))


def info(**values):
    base = {"progress": 0.0, "success": False, "force_head": 0.0, "force_elsewhere": 0.0,
            "force_on_human": 0.0, "ee_speed": 0.0}
    return {**base, **values}


# ----------------------------------------------------------------------------- the reward
def test_the_reward_terms_on_hand_set_infos():
    zero = np.zeros(7)
    terms = ppo.reward_terms(TASK, info(progress=0.3), 0.1, 0.2, 0.15, zero, False)
    assert terms["progress"] == pytest.approx(2.0)            # 10 x the gain 0.2
    assert terms["reach"] == pytest.approx(5.0 * 0.05)        # 5 per m closer
    assert terms["success"] == 0.0 and terms["safety"] == 0.0 and terms["effort"] == 0.0
    # moving away takes the approach payment back
    assert ppo.reward_terms(TASK, info(), 0.0, 0.15, 0.2, zero, False)["reach"] == \
        pytest.approx(-0.25)
    assert ppo.reward_terms(TASK, info(success=True), 0.0, 0, 0, zero, True)["success"] == 10.0
    # over a limit: the excess as a share of the limit, each term capped at 5
    at_limit = info(force_head=10.0, force_elsewhere=20.0, force_on_human=50.0, ee_speed=1.0)
    assert ppo.reward_terms(TASK, at_limit, 0, 0, 0, zero, False)["safety"] == 0.0
    over = info(force_head=15.0, ee_speed=3.0, force_on_human=5000.0)
    assert ppo.reward_terms(TASK, over, 0, 0, 0, zero, False)["safety"] == \
        pytest.approx(-(0.5 + 2.0 + 5.0))
    # effort: 0.01 |a|^2 of the clipped action
    assert ppo.reward_terms(TASK, info(), 0, 0, 0, np.full(7, 2.0), False)["effort"] == \
        pytest.approx(-0.07)


def test_the_safety_limits_are_the_rollout_labels_limits():
    from policystop.policy.labels import SAFETY_LIMITS

    assert ppo.SAFETY_LIMITS == SAFETY_LIMITS


def test_the_wrapper_sums_its_terms_and_its_progress_term_is_the_envs_reward():
    bare, wrapped = make_env(TASK), ppo.CaregivingReward(make_env(TASK))
    bare.reset(seed=4)
    wrapped.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(15):
        action = rng.uniform(-1, 1, 7)
        _, env_reward, *_ = bare.step(action)
        _, reward, _, _, step_info = wrapped.step(action)
        terms = step_info["reward_terms"]
        assert reward == pytest.approx(sum(terms.values()))
        assert terms["progress"] == pytest.approx(10.0 * env_reward)
    bare.close()
    wrapped.close()


# ----------------------------------------------------------------------------- training
def weights(model_dir):
    from stable_baselines3 import PPO

    return PPO.load(model_dir / ppo.MODEL_FILE, device="cpu").policy.state_dict()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The tiny config trained twice from the same seed, in two directories."""
    root = tmp_path_factory.mktemp("ppo")
    reports = [ppo.train_expert(ppo.TrainConfig(**TINY), root / name, progress=False)
               for name in ("a", "b")]
    return root, reports


def test_training_is_seeded_checkpointed_and_plotted(trained):
    root, (first, _) = trained
    a, b = weights(root / "a"), weights(root / "b")
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    other = ppo.train_expert(ppo.TrainConfig(**{**TINY, "seed": 4, "timesteps": 128}),
                             root / "c", progress=False)
    assert other.timesteps == 128
    assert any(not torch.equal(a[k], weights(root / "c")[k]) for k in a)
    # the same weights have the same name, saved at another time; other weights another name
    assert ppo.model_sha(root / "a") == ppo.model_sha(root / "b") != ppo.model_sha(root / "c")
    assert first.timesteps == 256 and [c["timesteps"] for c in first.curve] == [128, 256]
    for name in (ppo.MODEL_FILE, ppo.NORM_FILE, ppo.STATE_FILE, ppo.CURVE_FILE):
        assert (root / "a" / name).exists()
    assert (root / "a" / ppo.BEST_DIR / ppo.MODEL_FILE).exists()
    state = json.loads((root / "a" / ppo.STATE_FILE).read_text())
    assert state["config"]["task"] == TASK and state["timesteps"] == 256


def test_resume_continues_the_step_count(trained, tmp_path):
    import shutil

    root, _ = trained
    shutil.copytree(root / "a", tmp_path / "m")
    with pytest.raises(ValueError, match="already holds a model"):
        ppo.train_expert(ppo.TrainConfig(**TINY), tmp_path / "m", progress=False)
    report = ppo.train_expert(ppo.TrainConfig(**{**TINY, "timesteps": 384}), tmp_path / "m",
                              resume=True, progress=False)
    assert report.timesteps == 384
    assert [c["timesteps"] for c in report.curve] == [128, 256, 384]
    assert json.loads((tmp_path / "m" / ppo.STATE_FILE).read_text())["timesteps"] == 384
    assert any(not torch.equal(weights(root / "a")[k], weights(tmp_path / "m")[k])
               for k in weights(root / "a"))


def test_the_time_limit_stops_training(tmp_path):
    report = ppo.train_expert(ppo.TrainConfig(**{**TINY, "timesteps": 10_000,
                                                 "time_limit_min": 0.0}),
                              tmp_path / "m", progress=False)
    assert report.timesteps < 10_000 and not report.reached_target
    assert len(report.curve) == 1  # evaluated once at the stop


# ----------------------------------------------------------------------------- collect
def test_collect_with_the_ppo_expert_writes_its_deterministic_actions(trained, tmp_path,
                                                                      monkeypatch):
    from policystop.cli import main
    from policystop.envs.arm_manipulation import ArmManipulationEnv

    root, _ = trained
    # an untrained expert never succeeds: success after 6 steps here, so that episodes are kept
    # (the workers are forked and inherit the patch)
    monkeypatch.setattr(ArmManipulationEnv, "is_success", lambda self: self.steps >= 6)
    out = tmp_path / "ppo.zarr"
    assert main(["collect", "--task", TASK, "--episodes", "2", "--out", str(out), "--expert", "ppo",
                 "--expert-model", str(root / "a"), "--workers", "1", "--seed-start", "7"]) == 0
    store = EpisodeStore(out)
    assert len(store) == 2 and not store.is_plain_replay_buffer
    assert store.meta("seed").tolist() == [7, 8] and store.meta("success").all()
    assert store.attrs["source"] == f"ppo:{ppo.model_sha(root / 'a' / ppo.BEST_DIR)}"
    assert store.attrs["generator"] == "ppo-expert" and store.attrs["task"] == TASK
    assert store.attrs["expert_noise_std"] == 0.0
    expert = ppo.PPOExpert.load(root / "a")
    for episode in store:
        assert episode.state.shape == (6, 30) and episode.action.dtype == np.float32
        np.testing.assert_array_equal(
            episode.action, np.stack([expert.mean_action(s) for s in episode.state]))
    # the same seed replays the same episode
    replay = expert.episode(make_env(TASK), 7)
    np.testing.assert_array_equal(replay.states, store[0].state)
    # a store is topped up only by the demonstrator that began it
    with pytest.raises(SystemExit, match="holds demonstrations of 'ppo:"):
        main(["collect", "--task", TASK, "--episodes", "3", "--out", str(out), "--workers", "1"])
    with pytest.raises(SystemExit, match="needs --expert-model"):
        main(["collect", "--task", TASK, "--episodes", "1", "--out", str(tmp_path / "x.zarr"),
              "--expert", "ppo"])
    with pytest.raises(SystemExit, match="trained on arm_manipulation, not scratch_itch"):
        main(["collect", "--task", "scratch_itch", "--episodes", "1", "--out",
              str(tmp_path / "y.zarr"), "--expert", "ppo", "--expert-model", str(root / "a")])


def test_sim_benchmark_measures_the_ppo_expert(trained, capsys, monkeypatch):
    from policystop.cli import main
    from policystop.envs.arm_manipulation import ArmManipulationEnv
    from policystop.sim_benchmark import benchmark_tasks

    root, _ = trained
    expert = ppo.PPOExpert.load(root / "a")
    env = make_env(TASK)
    lengths = [len(expert.episode(env, seed).actions) for seed in (4, 5)]
    # the pool's workers run the same expert on the same seeds (fork inherits the patch below,
    # which the direct episodes above did not have: a success after 6 steps)
    results = next(benchmark_tasks([TASK], 2, seed_start=4, workers=1,
                                   expert_model=str(root / "a"))).results
    # the untrained expert, not the scripted demonstrator (which succeeds in about 80 steps)
    assert [r.steps for r in results] == lengths and not any(r.success for r in results)
    monkeypatch.setattr(ArmManipulationEnv, "is_success", lambda self: self.steps >= 6)
    assert main(["sim-benchmark", "--task", TASK, "--seeds", "2", "--workers", "1",
                 "--expert-model", str(root / "a")]) == 1  # 6-step demos miss the length target
    assert "success 100.0% (2/2)" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="trained on arm_manipulation, not feeding"):
        main(["sim-benchmark", "--task", "feeding", "--expert-model", str(root / "a")])
    with pytest.raises(SystemExit, match="needs the one --task"):
        main(["sim-benchmark", "--expert-model", str(root / "a")])


def test_noise_is_seeded_and_stated(trained):
    root, _ = trained
    noisy = ppo.PPOExpert.load(root / "a", noise_std=0.3)
    assert noisy.source.endswith("+noise0.3")
    obs = np.zeros(30, np.float32)
    noisy.reset(5)
    first = [noisy.act(obs) for _ in range(3)]
    noisy.reset(5)
    again = [noisy.act(obs) for _ in range(3)]
    np.testing.assert_array_equal(np.stack(first), np.stack(again))
    assert not np.array_equal(first[0], noisy.mean_action(obs))


# ----------------------------------------------------------------------------- --demonstrations
def write_store(path, n=3, obs_dim=30, task=TASK, seed=0):
    rng = np.random.default_rng(seed)
    with EpisodeWriter(path, attrs={"task": task}) as writer:
        for i in range(n):
            writer.append(Episode(state=rng.normal(size=(5, obs_dim)).astype(np.float32),
                                  action=rng.normal(size=(5, 7)).astype(np.float32),
                                  meta={"seed": i, "success": True}))
    return path


def test_demonstration_specs_are_parsed_or_refused(trained, tmp_path):
    from policystop.benchmark.sources import DemonstrationSpecError, parse_demonstrations

    root, _ = trained
    store = write_store(tmp_path / "teleop.zarr")
    assert parse_demonstrations("scripted").kind == "scripted"
    assert parse_demonstrations("scripted").identity() is None
    source = parse_demonstrations(f"ppo:{root / 'a'}")
    assert (source.kind, source.path) == ("ppo", (root / "a").resolve())
    assert source.identity() == {"kind": "ppo",
                                 "source": f"ppo:{ppo.model_sha(root / 'a' / ppo.BEST_DIR)}"}
    assert parse_demonstrations(f"teleop:{store}").kind == "teleop"
    assert parse_demonstrations(str(store)).kind == "store"
    assert "teleoperated demonstrations, copied from" in parse_demonstrations(
        f"teleop:{store}").describe()
    for spec, message in [("ppo", "needs a path"), ("teleop:", "needs a path"),
                          (f"ppo:{tmp_path}", "no PPO model"),
                          ("teleop:/no/such.zarr", "does not exist"),
                          (str(tmp_path / "nothing"), "does not exist"),
                          (str(tmp_path), "not a zarr store"), ("scripted2", "does not exist")]:
        with pytest.raises(DemonstrationSpecError, match=message):
            parse_demonstrations(spec)


def test_the_benchmark_refuses_a_bad_spec_before_running(tmp_path):
    from policystop.cli import main

    with pytest.raises(SystemExit, match="needs a path: scripted | ppo:<model dir>"):
        main(["benchmark", "--preset", "smoke", "--tasks", TASK, "--workdir", str(tmp_path),
              "--demonstrations", "ppo"])
    assert not any(tmp_path.iterdir())


def stage_params(monkeypatch, config, task=TASK):
    """Every stage prepare_policy would run, by name -> params (nothing is run)."""
    from policystop.benchmark import pipeline
    from policystop.benchmark.stages import TaskPaths

    seen = {}
    monkeypatch.setattr(pipeline.Stage, "run", lambda self, fn: seen.update({self.name: self.params}))
    pipeline.prepare_policy(TaskPaths(config.workdir / task, config.models, task), config)
    seen[f"{task}/detector-envelope"] = pipeline.detector_stage(
        TaskPaths(config.workdir / task, config.models, task), config, "envelope").params
    return seen


def test_the_source_is_a_stage_parameter_and_scripted_adds_none(monkeypatch, tmp_path):
    from policystop.benchmark.presets import BenchmarkConfig

    scripted = stage_params(monkeypatch, BenchmarkConfig(preset_name="smoke", tasks=(TASK,),
                                                         workdir=tmp_path))
    # the default's records are those written before the option existed
    assert scripted[f"{TASK}/collect"] == {"episodes": 20, "seed_start": 0,
                                           "env": "policystop/ArmManipulation-v0"}
    assert scripted[f"{TASK}/train-policy"] == {"env": "policystop/ArmManipulation-v0", "iters": 4,
                                                "seed": 0, "demos": 20}
    assert all('"demonstrations": {' not in json.dumps(p) for p in scripted.values())
    store = write_store(tmp_path / "given.zarr", n=20)
    teleop = stage_params(monkeypatch, BenchmarkConfig(preset_name="smoke", tasks=(TASK,),
                                                       workdir=tmp_path,
                                                       demonstrations=f"teleop:{store}"))
    assert teleop.keys() == scripted.keys()
    for name, params in teleop.items():  # every stage built on the demonstrations changes
        assert params != scripted[name], name
        assert '"kind": "teleop"' in json.dumps(params), name
    other = stage_params(monkeypatch, BenchmarkConfig(
        preset_name="smoke", tasks=(TASK,), workdir=tmp_path,
        demonstrations=str(write_store(tmp_path / "other.zarr", n=20, seed=1))))
    assert other[f"{TASK}/collect"] != teleop[f"{TASK}/collect"]


def test_a_given_store_is_copied_in_not_collected(tmp_path):
    from policystop.benchmark.sources import (DemonstrationSpecError, copy_store,
                                              parse_demonstrations)

    store = write_store(tmp_path / "given.zarr", n=4)
    out = tmp_path / "work" / "demos.zarr"
    out.parent.mkdir()
    copy_store(parse_demonstrations(str(store)), TASK, 4, out)
    copied = EpisodeStore(out)
    assert len(copied) == 4
    np.testing.assert_array_equal(copied.data("action"), EpisodeStore(store).data("action"))
    with pytest.raises(DemonstrationSpecError, match="holds 4 episodes; the preset asks for 5"):
        copy_store(parse_demonstrations(str(store)), TASK, 5, out)
    with pytest.raises(DemonstrationSpecError, match="not feeding"):
        copy_store(parse_demonstrations(str(store)), "feeding", 4, out)
    wrong = write_store(tmp_path / "wrong.zarr", obs_dim=12, task=None)
    with pytest.raises(DemonstrationSpecError, match="states of 12"):
        copy_store(parse_demonstrations(str(wrong)), TASK, 1, out)


def test_the_summary_states_the_demonstration_source():
    from policystop.benchmark.reports import summary_markdown

    result = {"evaluation": {"n_episodes": 4, "label_counts": {"failure": 2}, "results": []},
              "deployment": [], "paper_comparison": {"targets": []},
              "demonstrations": {"episodes": 20, "kind": "labelled", "note": "",
                                 "source": "a PPO expert ... (source: ppo:0123456789ab)"}}
    text = summary_markdown({"preset": "smoke", "tasks": [TASK], "seed": 0,
                             "seeds": {"test": [0, 3], "calibration": {TASK: "45 %"},
                                       "dynamics": {TASK: "none"}},
                             "versions": {"torch": "2.13.0", "git_commit": "0" * 40},
                             "seconds": 1.0, "results": {TASK: result}})
    assert "Demonstration source: a PPO expert ... (source: ppo:0123456789ab)." in text

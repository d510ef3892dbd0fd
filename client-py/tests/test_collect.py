import numpy as np

from policystop.collect import collect
from policystop.data import EpisodeStore
from policystop.envs import make_env
from policystop.experts import run_episode


def test_collect_keeps_seeded_successes_and_resumes(tmp_path):
    out = tmp_path / "feeding.zarr"
    report = collect("feeding", 3, out, seed_start=5, workers=2, progress=False)
    assert report.kept == 3
    store = EpisodeStore(out)
    assert len(store) == 3 and store.attrs["task"] == "feeding"
    assert store.meta("success").all()
    seeds = store.meta("seed").tolist()
    assert seeds == sorted(seeds) and seeds[0] >= 5
    # A stored episode is reproduced exactly from its seed in another process's env.
    env = make_env("feeding")
    replay = run_episode(env, seeds[0])
    env.close()
    np.testing.assert_array_equal(store[0].state, replay.states)
    np.testing.assert_array_equal(store[0].action, replay.actions)
    # Asking for more resumes after the last stored seed.
    collect("feeding", 4, out, seed_start=5, workers=2, progress=False)
    store = EpisodeStore(out)
    assert len(store) == 4 and store.meta("seed").tolist()[:3] == seeds
    assert store.meta("seed")[3] > seeds[-1]


def test_sim_benchmark_reports_the_limits_the_rollout_labels_use():
    from policystop.sim_benchmark import run_demonstration
    from policystop.policy.labels import exceeded_limits

    # The feeding demonstrator rarely touches the face at all, but seed 17 presses it past
    # 10 N; both verdicts must agree with the rollout labels' own function on the same episode.
    env = make_env("feeding")
    verdicts = {}
    for seed in (0, 17):
        infos = run_episode(env, seed).infos
        _, _, steps, _, exceeded = run_demonstration(("feeding", seed, None))
        assert steps == len(infos["force_head"])
        assert list(exceeded) == exceeded_limits(infos)
        verdicts[seed] = exceeded
    assert verdicts == {0: (), 17: ("force_head",)}


def test_a_plain_replay_buffer_stands_for_the_collected_demonstrations(tmp_path, capsys):
    """The benchmark's collect stage on the study's replay buffer: used as it is, never written."""
    import pytest
    from replay_buffers import random_episodes, write_replay_buffer

    out = tmp_path / "demos.zarr"
    write_replay_buffer(out, *random_episodes(0, [20, 30, 40], obs_dim=25, act_dim=7))
    files = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    report = collect("feeding", 3, out, workers=1, progress=False)
    assert (report.kept, report.attempted) == (3, 0)
    assert "treated as successful demonstrations (seed -1: not recorded); nothing collected" \
        in capsys.readouterr().err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == files
    # more than it holds cannot be topped up from a seed; other dimensions are another task's
    with pytest.raises(ValueError, match="cannot be topped up"):
        collect("feeding", 4, out, workers=1, progress=False)
    other = write_replay_buffer(tmp_path / "other.zarr",
                                *random_episodes(1, [20, 30], obs_dim=24, act_dim=7))
    with pytest.raises(ValueError, match="states of 24 .* but feeding has 25 and 7"):
        collect("feeding", 2, other, workers=1, progress=False)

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
        _, _, steps, _, exceeded = run_demonstration(("feeding", seed))
        assert steps == len(infos["force_head"])
        assert list(exceeded) == exceeded_limits(infos)
        verdicts[seed] = exceeded
    assert verdicts == {0: (), 17: ("force_head",)}

"""The policy subcommands, run through argparse as the main CLI runs them."""

from __future__ import annotations

import argparse

from policystop.data import EpisodeWriter
from policystop.commands.policy import register
from policystop.policy.diffusion import DiffusionPolicy, load_checkpoint

from policy.reach import OBS_DIM, reach_episodes


def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="policystop")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_train_policy_then_benchmark(tmp_path, capsys):
    demos = tmp_path / "demos.zarr"
    with EpisodeWriter(demos, mode="w", attrs={"task": "feeding"}) as writer:
        for seed, episode in enumerate(reach_episodes(10, seed=4)):
            writer.append({**episode, "meta": {"seed": seed, "success": True}})
    out = tmp_path / "runs" / "policy.pt"
    small = ["--down-dims", "16,32", "--horizon", "8", "--n-action-steps", "4", "--inference-steps", "3",
             "--batch-size", "16", "--eval-every", "4", "--threads", "1"]
    assert run_cli("train-policy", "--data", str(demos), "--out", str(out), "--iters", "8",
                   "--max-episodes", "6", "--seed", "5", "--learning-rate", "3e-4", *small) == 0
    checkpoint = load_checkpoint(out)
    assert checkpoint["iteration"] == 8 and checkpoint["config"]["task"] == "feeding"
    assert checkpoint["config"]["down_dims"] == (16, 32) and checkpoint["config"]["seed"] == 5
    assert checkpoint["config"]["learning_rate"] == 3e-4
    assert len(checkpoint["split"]["train_episodes"]) + len(checkpoint["split"]["val_episodes"]) == 6
    assert [record["iteration"] for record in checkpoint["history"]] == [4, 8]
    assert (tmp_path / "runs" / "policy.log.jsonl").read_text().count("\n") == 2
    assert DiffusionPolicy.from_checkpoint(out).config.obs_dim == OBS_DIM

    assert run_cli("policy-benchmark", "--policy", str(out), "--no-env", "--calls", "3") == 0
    printed = capsys.readouterr().out
    assert "policy call (3 DDIM steps" in printed and "policy alone over 200 steps" in printed

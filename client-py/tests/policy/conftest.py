"""Fixtures of the policy tests."""

from __future__ import annotations

import pytest
import torch

from policystop.policy.train import train

from .reach import reach_episodes, tiny_config


@pytest.fixture(autouse=True)
def one_thread():
    # The machine is shared; one thread also makes float results reproducible between runs.
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def trained_policy(tmp_path_factory) -> dict:
    """One tiny policy trained on reaching demonstrations, shared by the tests that only read it."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("policy") / "policy.pt"
    checkpoint = train(reach_episodes(40, seed=0), tiny_config(), out, progress=False)
    return {"path": out, "checkpoint": checkpoint}

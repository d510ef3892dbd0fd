"""Shared fixtures: one env per task for the whole session (building one takes ~0.1 s)."""

import pytest

from policystop.envs import TASKS, make_env


@pytest.fixture(scope="session")
def envs():
    built = {task: make_env(task) for task in TASKS}
    yield built
    for env in built.values():
        env.close()

"""The end-to-end fixtures, loaded as a pytest plugin (pytest.ini: `-p tests.plugin`): real
TorchScript bundles and real server processes, and the server logs of a failing test attached to
its report.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from policystop.client import StopCheckClient
from tests.fixtures import make_bundles
from tests.servers import FUNCTIONAL_STEP_DEADLINE_S, IDLE_TIMEOUT_MS, RUNNING, start_server


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.failed:
        for server in RUNNING:
            report.sections.append((f"server log: {server.name} (last 3000 chars)",
                                    server.log_tail(3000)))


# --------------------------------------------------------------------------------------------
# Bundles
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def fixtures(tmp_path_factory) -> make_bundles.FixtureSet:
    """The serving fixture bundles plus the corrupt ones, in one models directory."""
    models_dir = tmp_path_factory.mktemp("models")
    fixture_set = make_bundles.make_fixture_bundles(models_dir)
    make_bundles.make_corrupt_bundles(models_dir)
    return fixture_set


@pytest.fixture(scope="session")
def server_logs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("server-logs")


# --------------------------------------------------------------------------------------------
# Servers
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def server(fixtures, server_logs):
    """The main server: default limits (except the small message limit)."""
    process = start_server(fixtures.models_dir, server_logs, "main")
    yield process
    process.stop()


@pytest.fixture(scope="session")
def limits_server(fixtures, server_logs):
    """Two sessions at most, episodes capped at 5 steps."""
    process = start_server(fixtures.models_dir, server_logs, "limits",
                           "--max-sessions", "2", "--max-episode-steps", "5")
    yield process
    process.stop()


@pytest.fixture(scope="session")
def idle_server(fixtures, server_logs):
    process = start_server(fixtures.models_dir, server_logs, "idle",
                           "--idle-timeout-ms", str(IDLE_TIMEOUT_MS))
    yield process
    process.stop()


@pytest.fixture
def disposable_server(fixtures, server_logs, request):
    """A server of this test's own, for tests that stop, kill or shut it down."""
    process = start_server(fixtures.models_dir, server_logs, f"disposable-{request.node.name}",
                           "--shutdown-grace-ms", "2000")
    yield process
    process.stop()


# --------------------------------------------------------------------------------------------
# Clients
# --------------------------------------------------------------------------------------------

@pytest.fixture
def client(server):
    with StopCheckClient(server.target, step_deadline_s=FUNCTIONAL_STEP_DEADLINE_S) as c:
        yield c


@pytest.fixture
def episode_id(request) -> str:
    """An episode id unique to the test (ids must be unique among open sessions)."""
    return f"ep-{request.node.name}-{time.monotonic_ns()}"

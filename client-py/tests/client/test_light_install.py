"""The client stays installable and importable without the benchmark pipeline: a robot-side
controller needs grpcio, protobuf and numpy, not torch, the simulator or the plotting stack."""

from __future__ import annotations

import importlib.metadata
import json
import subprocess
import sys

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

DISTRIBUTION = "policystop"
# The extra that carries everything but the client.
PIPELINE_EXTRA = "pipeline"
# Named here as well as read from the metadata, so neither test depends only on what it checks.
HEAVY = frozenset({"torch", "pybullet", "gymnasium", "matplotlib", "scipy", "zarr"})


def requirements() -> list[Requirement]:
    return [Requirement(line) for line in importlib.metadata.requires(DISTRIBUTION) or ()]


def core_requirements() -> set[str]:
    """Distributions required whatever extras are asked for."""
    return {canonicalize_name(r.name) for r in requirements()
            if r.marker is None or r.marker.evaluate({"extra": ""})}


def extra_requirements(extra: str) -> set[str]:
    return {canonicalize_name(r.name) for r in requirements()
            if r.marker is not None and r.marker.evaluate({"extra": extra})
            and not r.marker.evaluate({"extra": ""})}


def modules_of(distributions: set[str]) -> set[str]:
    """The top-level modules that the installed `distributions` provide."""
    return {module for module, owners in importlib.metadata.packages_distributions().items()
            if any(canonicalize_name(owner) in distributions for owner in owners)}


def modules_loaded_by(statement: str) -> set[str]:
    """Top-level modules in `sys.modules` after running `statement` in a fresh interpreter."""
    code = (f"{statement}\nimport json, sys\n"
            "print(json.dumps(sorted({name.split('.')[0] for name in sys.modules})))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    return set(json.loads(done.stdout.splitlines()[-1]))


def test_core_requirements_leave_the_pipeline_to_its_extra():
    core = core_requirements()
    pipeline = extra_requirements(PIPELINE_EXTRA)
    assert {"grpcio", "protobuf", "numpy"} <= core, core
    assert not core & HEAVY, f"the client's own requirements name {sorted(core & HEAVY)}"
    assert not core & pipeline, f"required both always and by the extra: {sorted(core & pipeline)}"
    assert HEAVY <= pipeline, f"the {PIPELINE_EXTRA} extra lacks {sorted(HEAVY - pipeline)}"


def test_importing_the_client_loads_no_pipeline_package():
    # grpcio's own add-ons (health checking) are left out: `import grpc` loads them itself
    # wherever they are installed.
    pipeline = {name for name in extra_requirements(PIPELINE_EXTRA)
                if not name.startswith("grpcio")}
    forbidden = HEAVY | (modules_of(pipeline) - modules_of(core_requirements()))
    loaded = modules_loaded_by("import policystop.client")
    assert "policystop" in loaded and "grpc" in loaded
    assert not loaded & forbidden, \
        f"import policystop.client loads {sorted(loaded & forbidden)}"

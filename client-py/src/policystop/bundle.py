"""Detector bundles: a TorchScript module plus its manifest (docs/bundle-format.md).

The Rust server loads what `write_bundle` writes; `load_bundle` gives Python the same module for
parity tests and offline use.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

SCHEMA_VERSION = 1
MODULE_FILE = "module.pt"
MANIFEST_FILE = "manifest.json"
AGGREGATIONS = ("instantaneous", "running_max")
CALIBRATION_SOURCES = ("demonstrations", "rollouts")
# Most planned actions per step a manifest may declare (the server's limit too): every buffered
# step of every session holds its plan.
MAX_PLAN_STEPS = 64
# Most monitor sensor channels a manifest may declare, and the longest name (the server's limits)
MAX_SENSORS = 32
MAX_SENSOR_NAME_BYTES = 64


class BundleError(ValueError):
    """A bundle that cannot be written or read as specified."""


@dataclass
class Calibration:
    method: str
    alpha: float
    n_episodes: int
    source: str
    thresholds: list[float]
    # Of n_episodes, those that set the conformal quantile (the rest fit the band). Bundles made
    # before this field existed lack it; the false-stop bound then counts the test sample only.
    n_conformal: int | None = None

    def validate(self, max_horizon: int) -> None:
        if self.source not in CALIBRATION_SOURCES:
            raise BundleError(f"calibration source {self.source!r} not in {CALIBRATION_SOURCES}")
        if not 0.0 < self.alpha < 1.0:
            raise BundleError(f"alpha {self.alpha} outside (0, 1)")
        if len(self.thresholds) != max_horizon:
            raise BundleError(
                f"{len(self.thresholds)} thresholds for a horizon of {max_horizon} steps")
        if not all(math.isfinite(t) for t in self.thresholds):
            raise BundleError("thresholds must be finite")
        if self.n_conformal is not None and not 1 <= self.n_conformal <= self.n_episodes:
            raise BundleError(f"n_conformal {self.n_conformal} outside 1..={self.n_episodes}")


@dataclass
class Manifest:
    kind: str
    obs_dim: int
    act_dim: int
    max_horizon: int
    aggregation: str
    module_sha256: str = ""
    torch_version: str = field(default_factory=lambda: torch.__version__.split("+")[0])
    calibration: Calibration | None = None
    training: dict[str, Any] = field(default_factory=dict)
    module_file: str = MODULE_FILE
    schema_version: int = SCHEMA_VERSION
    # H > 0: the module reads, with every step, the policy's planned chunk of H actions from that
    # step on; its `act` rows are then act_dim * (1 + H) wide (the action, then the plan).
    # Bundles made before this field existed read none.
    plan_steps: int = 0
    # The monitor sensor channels (`envs.MONITOR_SENSORS`' names) the module reads with every
    # step, in order; its `obs` rows are then obs_dim + len(sensors) wide (the observation, then
    # the readings). Bundles made before this field existed read none.
    sensors: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if self.aggregation not in AGGREGATIONS:
            raise BundleError(f"aggregation {self.aggregation!r} not in {AGGREGATIONS}")
        for name in ("obs_dim", "act_dim", "max_horizon"):
            if getattr(self, name) < 1:
                raise BundleError(f"{name} must be >= 1")
        if not isinstance(self.plan_steps, int) or not 0 <= self.plan_steps <= MAX_PLAN_STEPS:
            raise BundleError(f"plan_steps {self.plan_steps!r} outside 0..={MAX_PLAN_STEPS}")
        if (not isinstance(self.sensors, list) or len(self.sensors) > MAX_SENSORS
                or len(set(self.sensors)) != len(self.sensors)
                or not all(isinstance(n, str) and 0 < len(n.encode()) <= MAX_SENSOR_NAME_BYTES
                           for n in self.sensors)):
            raise BundleError(f"sensors {self.sensors!r}: at most {MAX_SENSORS} distinct names "
                              f"of 1 to {MAX_SENSOR_NAME_BYTES} bytes")
        if self.calibration is not None:
            self.calibration.validate(self.max_horizon)

    @property
    def obs_width(self) -> int:
        """Width of one row of the module's `obs` input: the observation, then its sensors."""
        return self.obs_dim + len(self.sensors)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Manifest":
        raw = json.loads(text)
        calibration = raw.pop("calibration", None)
        manifest = cls(**raw, calibration=Calibration(**calibration) if calibration else None)
        manifest.validate()
        return manifest


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def write_bundle(directory: str | os.PathLike, module: torch.jit.ScriptModule,
                 manifest: Manifest) -> Path:
    """Writes module and manifest atomically: a reader sees the old bundle or the new, never half."""
    directory = Path(directory)
    manifest.validate()
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        torch.jit.save(module, str(staging / manifest.module_file))
        manifest.module_sha256 = sha256_file(staging / manifest.module_file)
        (staging / MANIFEST_FILE).write_text(manifest.to_json() + "\n")
        # mkdtemp makes the directory 0700; a server running as another user must read it.
        staging.chmod(0o755)
        if directory.exists():
            shutil.rmtree(directory)
        os.replace(staging, directory)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return directory


def read_manifest(directory: str | os.PathLike) -> Manifest:
    return Manifest.from_json((Path(directory) / MANIFEST_FILE).read_text())


def set_calibration(directory: str | os.PathLike, calibration: Calibration) -> Manifest:
    """Replaces a bundle's calibration in place; the module and its hash stay untouched."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    manifest.calibration = calibration
    manifest.validate()
    tmp = directory / (MANIFEST_FILE + ".tmp")
    tmp.write_text(manifest.to_json() + "\n")
    os.replace(tmp, directory / MANIFEST_FILE)
    return manifest


def load_bundle(directory: str | os.PathLike) -> tuple[torch.jit.ScriptModule, Manifest]:
    """Loads a bundle for Python use after the same hash check the server makes."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    module_path = directory / manifest.module_file
    actual = sha256_file(module_path)
    if actual != manifest.module_sha256:
        raise BundleError(f"{module_path}: sha256 {actual} != manifest {manifest.module_sha256}")
    module = torch.jit.load(str(module_path), map_location="cpu")
    module.eval()
    return module, manifest


def aggregate(raw: torch.Tensor, aggregation: str) -> torch.Tensor:
    """The server's aggregation of raw prefix scores [..., T] (for parity checks in Python)."""
    if aggregation == "instantaneous":
        return raw
    if aggregation == "running_max":
        return torch.cummax(raw, dim=-1).values
    raise BundleError(f"unknown aggregation {aggregation!r}")

"""Where a task's files lie, and the record that lets a rerun skip a finished stage.

Every stage records what it was run with in `<workdir>/<task>/stages/<stage>.json`
(`{"params": ..., "seconds": ...}`); a stage whose record matches and whose outputs exist is
skipped, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable


def log(message: str) -> None:
    print(f"[benchmark {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


@dataclass
class TaskPaths:
    root: Path
    models: Path
    task: str

    @property
    def demos(self) -> Path:
        return self.root / "demos.zarr"

    @property
    def policy(self) -> Path:
        return self.root / "policy.pt"

    @property
    def test(self) -> Path:
        return self.root / "test.zarr"

    @property
    def calibration(self) -> Path:
        return self.root / "calibration.zarr"

    @property
    def dynamics(self) -> Path:
        return self.root / "dynamics.zarr"

    def bundle(self, kind: str) -> Path:
        return self.models / f"{self.task}-{kind}"

    def guarded(self, kind: str) -> Path:
        return self.root / "guarded" / f"{kind}.zarr"


class Stage:
    """Runs `fn` unless the record of an identical earlier run exists and its outputs are there."""

    def __init__(self, paths: TaskPaths, name: str, params: dict, outputs: list[Path]):
        self.record = paths.root / "stages" / f"{name}.json"
        # as the record will hold them (tuples become lists), so that an equal record compares equal
        self.name, self.outputs = f"{paths.task}/{name}", outputs
        self.params = json.loads(json.dumps(params))

    def done(self) -> bool:
        if not self.record.exists() or not all(p.exists() for p in self.outputs):
            return False
        return json.loads(self.record.read_text()).get("params") == self.params

    def run(self, fn: Callable[[], object]) -> None:
        if self.done():
            log(f"{self.name}: up to date, skipped")
            return
        if self.record.exists():
            # finished before with other parameters: start over (an interrupted run has no
            # record, and keeps its outputs to resume from)
            log(f"{self.name}: parameters changed, removing its old outputs")
            self.record.unlink()
            for output in self.outputs:
                if output.is_dir():
                    shutil.rmtree(output)
                elif output.exists():
                    output.unlink()
        log(f"{self.name}: running")
        started = time.perf_counter()
        fn()
        self.record.parent.mkdir(parents=True, exist_ok=True)
        self.record.write_text(json.dumps({"params": self.params,
                                           "seconds": round(time.perf_counter() - started, 1)}, indent=2))
        log(f"{self.name}: done in {time.perf_counter() - started:.0f} s")

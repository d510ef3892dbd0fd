"""Where the benchmark's demonstrations come from: `--demonstrations SPEC`.

    scripted            the task's scripted demonstrator, collected from seed 0 (the default)
    ppo:<model dir>     a PPO expert trained by `policystop train-expert`, collected from seed 0
                        with its deterministic action (policystop.experts.ppo)
    teleop:<zarr>       a store of teleoperated demonstrations, copied in, not collected
    <path>              any other store or diffusion-policy replay buffer, copied in

`parse_demonstrations(spec)` refuses a spec it cannot use, with a message that says why. A
source's `identity()` is a stage parameter of the collect stage and of every stage built on the
demonstrations: None for `scripted`, so the default leaves every stage record as it was; the
model's hash for a PPO expert; the store's episode ends and actions (hashed) for a given store, so
that another store, or the same path rewritten, reruns them.
"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass
from pathlib import Path

KINDS = ("scripted", "ppo", "teleop", "store")
SPEC_HELP = "scripted | ppo:<model dir> | teleop:<zarr> | <path to a store or replay buffer>"


class DemonstrationSpecError(ValueError):
    pass


@dataclass(frozen=True)
class DemonstrationSource:
    kind: str                 # one of KINDS
    path: Path | None = None  # the model directory (ppo) or the store (teleop, store)

    @property
    def spec(self) -> str:
        return {"scripted": "scripted", "ppo": f"ppo:{self.path}", "teleop": f"teleop:{self.path}",
                "store": str(self.path)}[self.kind]

    @property
    def collects(self) -> bool:
        """Whether the collect stage runs a demonstrator (else it copies a store in)."""
        return self.kind in ("scripted", "ppo")

    def identity(self) -> dict | None:
        """The stage parameter (None: the scripted default, which adds none)."""
        if self.kind == "scripted":
            return None
        if self.kind == "ppo":
            from policystop.experts.ppo import expert_source

            return {"kind": "ppo", "source": expert_source(self.path)}
        return {"kind": self.kind, "store": store_fingerprint(self.path)}

    def describe(self) -> str:
        """For the reports: which source made the demonstrations."""
        if self.kind == "scripted":
            return "the task's scripted demonstrator (source: scripted)"
        if self.kind == "ppo":
            from policystop.experts.ppo import expert_source

            return (f"a PPO expert trained by `policystop train-expert`, {self.path} (source: "
                    f"{expert_source(self.path)}, deterministic actions)")
        what = "teleoperated demonstrations" if self.kind == "teleop" else "the given store"
        return f"{what}, copied from {self.path} (source: {self.kind}:{store_fingerprint(self.path)})"


def store_fingerprint(path: Path) -> str:
    """12 hex digits of the SHA-256 of a store's episode ends and actions."""
    from policystop.data import EpisodeStore

    store = EpisodeStore(path)
    digest = hashlib.sha256(store.episode_ends.tobytes())
    digest.update(store.data("action").tobytes() if len(store) else b"")
    return digest.hexdigest()[:12]


def parse_demonstrations(spec: str) -> DemonstrationSource:
    """The source a `--demonstrations` value names (see the module docstring)."""
    from policystop.data import EpisodeStore
    from policystop.data.store import StoreError

    spec = spec.strip()
    if spec == "scripted":
        return DemonstrationSource("scripted")
    if spec in ("ppo", "teleop", "ppo:", "teleop:"):
        raise DemonstrationSpecError(f"--demonstrations {spec!r} needs a path: {SPEC_HELP}")
    if spec.startswith("ppo:"):
        from policystop.experts.ppo import resolve_model_dir

        path = Path(spec[len("ppo:"):]).expanduser().resolve()
        try:
            resolve_model_dir(path)
        except ValueError as error:
            raise DemonstrationSpecError(f"--demonstrations {spec}: {error}") from None
        return DemonstrationSource("ppo", path)
    kind, raw = ("teleop", spec[len("teleop:"):]) if spec.startswith("teleop:") else ("store", spec)
    path = Path(raw).expanduser().resolve()
    if not path.exists():
        raise DemonstrationSpecError(f"--demonstrations {spec!r}: {path} does not exist; expected "
                                     f"{SPEC_HELP}")
    try:
        store = EpisodeStore(path)
    except StoreError as error:
        raise DemonstrationSpecError(f"--demonstrations {spec!r}: {error}") from None
    if len(store) == 0:
        raise DemonstrationSpecError(f"--demonstrations {spec!r}: {path} holds no episodes")
    return DemonstrationSource(kind, path)


def copy_store(source: DemonstrationSource, task: str, episodes: int, out: Path) -> None:
    """The given store as the task's demonstrations: checked, then copied to `out` whole (all of
    its episodes are used; it needs at least the preset's `episodes`)."""
    from policystop.collect import check_widths
    from policystop.data import EpisodeStore

    store = EpisodeStore(source.path)
    stored_task = store.attrs.get("task")
    if stored_task not in (None, task):
        raise DemonstrationSpecError(f"{source.path} holds {stored_task} demonstrations, not {task}")
    try:
        check_widths(store, task)
    except ValueError as error:
        raise DemonstrationSpecError(str(error)) from None
    if len(store) < episodes:
        raise DemonstrationSpecError(f"{source.path} holds {len(store)} episodes; the preset asks "
                                     f"for {episodes}")
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(source.path, out)

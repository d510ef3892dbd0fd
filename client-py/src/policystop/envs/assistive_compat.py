"""Opt-in compatibility mode: the study author's AssistiveGym fork on PyPI pybullet.

The fork (`titardrew/assistive-gym`, HEAD 7893a11) was written for Zackory Erickson's patched
bullet3, and it imports packages at load that its Jaco tasks never use. `load_fork(compat=True)`
makes it run on PyPI pybullet 3.2.7 without changing a file of it:

* **unused imports**: `ray` (RLlib's multi-agent base class, `register_env`), `keras`
  (`load_model` of the human-limits network, used only by a controllable human), `smplx`,
  `trimesh` and `screeninfo` get stand-in modules when they are not installed. The stand-in
  `load_model` returns an object that raises if it is ever called.
* **pybullet** is replaced, in the fork's modules only, by `BulletCompat`, which forwards every
  call to pybullet and emulates the patched bullet3's extensions:
  - `createMultiBody(linkLowerLimits=, linkUpperLimits=)`: the limits are applied with
    `changeDynamics(jointLowerLimit=, jointUpperLimit=)` to the movable joints only (a limit on a
    fixed joint, whose limits are (0, 0), would change its contacts) and reported back by
    `getJointInfo`, which in PyPI pybullet does not report limits set through `changeDynamics`;
  - `createMultiBody(batchPositions=)` returns the last body's id, as the fork expects (PyPI
    returns the tuple of ids);
  - `setGravity(..., body=b)`, a per-body gravity: before every `stepSimulation` each link of `b`
    gets the external force m·(g_b − g_world) at its centre of mass.
* **seeding**: the fork seeds a gymnasium numpy `Generator` and then calls `RandomState` methods
  (`randint`, `randn`, `seed`); its `seeding.np_random` is made to return a `RandomState`.

This is emulated physics: results are deterministic on PyPI pybullet but are not bit-equal to a
run on Zackory's bullet3 (docs/assistive-gym.md).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import types
from pathlib import Path

import numpy as np
import pybullet

FORK_PATH_ENV = "POLICYSTOP_ASSISTIVE_GYM"  # a checkout of the fork (the folder holding assistive_gym/)
COMPAT_ENV = "POLICYSTOP_ASSISTIVE_GYM_COMPAT"  # "1": the compatibility mode (--assistive-gym-compat)
UNUSED_IMPORTS = ("ray", "keras", "smplx", "trimesh", "screeninfo")
FORK_URL = "https://github.com/titardrew/assistive-gym"


class AssistiveGymMissing(ImportError):
    """The fork cannot be imported; the message says what is missing and how to get it."""


class _Unavailable:
    """Stands in for something the Jaco tasks never call; calling it is an error."""

    def __init__(self, name: str):
        self._name = name

    def __call__(self, *args, **kwargs):
        raise RuntimeError(f"{self._name} is not installed: the compatibility mode replaced it "
                           "because the Jaco tasks with a static human do not use it")

    def __getattr__(self, attribute):
        if attribute.startswith("__"):
            raise AttributeError(attribute)
        return _Unavailable(f"{self._name}.{attribute}")


class _MultiAgentEnv:
    """RLlib's MultiAgentEnv base class, only inherited by the fork's co-optimisation envs."""


def _stand_in_modules() -> dict[str, types.ModuleType]:
    def module(name: str, **attributes) -> types.ModuleType:
        made = types.ModuleType(name)
        made.__dict__.update(attributes)
        made.__policystop_stand_in__ = True
        return made

    return {
        "ray": module("ray"),
        "ray.rllib": module("ray.rllib"),
        "ray.rllib.env": module("ray.rllib.env"),
        "ray.rllib.env.multi_agent_env": module("ray.rllib.env.multi_agent_env",
                                                MultiAgentEnv=_MultiAgentEnv),
        "ray.tune": module("ray.tune"),
        "ray.tune.registry": module("ray.tune.registry", register_env=lambda *a, **k: None),
        "keras": module("keras"),
        "keras.models": module("keras.models",
                               load_model=lambda *a, **k: _Unavailable("the human-limits model")),
        "smplx": module("smplx"),
        "trimesh": module("trimesh"),
        "screeninfo": module("screeninfo", get_monitors=_Unavailable("screeninfo.get_monitors")),
    }


def install_stand_ins() -> list[str]:
    """Stand-in modules for the fork's unused imports that are not installed; returns their names."""
    missing = {top for top in UNUSED_IMPORTS
               if top not in sys.modules and importlib.util.find_spec(top) is None}
    installed = []
    for name, module in _stand_in_modules().items():
        if name.split(".")[0] in missing:
            sys.modules[name] = module
            installed.append(name)
    return installed


class BulletCompat(types.ModuleType):
    """pybullet with the patched bullet3's extensions that the fork calls (see the module doc)."""

    def __init__(self, bullet=pybullet):
        super().__init__("pybullet")
        self._bullet = bullet
        # per client: world gravity; {body: gravity}; {body: {joint: (lower, upper)}}; masses
        self._world_gravity: dict[int, np.ndarray] = {}
        self._body_gravity: dict[int, dict[int, np.ndarray]] = {}
        self._joint_limits: dict[int, dict[int, dict[int, tuple[float, float]]]] = {}
        self._masses: dict[tuple[int, int], np.ndarray] = {}

    def __getattr__(self, name):
        return getattr(self._bullet, name)

    # --------------------------------------------------------------- client bookkeeping
    def _forget(self, client: int) -> None:
        self._world_gravity.pop(client, None)
        self._body_gravity.pop(client, None)
        self._joint_limits.pop(client, None)
        self._masses = {key: value for key, value in self._masses.items() if key[0] != client}

    def connect(self, *args, **kwargs):
        client = self._bullet.connect(*args, **kwargs)
        self._forget(client)  # a reused id starts clean
        return client

    def disconnect(self, physicsClientId=0):
        self._forget(physicsClientId)
        return self._bullet.disconnect(physicsClientId=physicsClientId)

    def resetSimulation(self, *args, physicsClientId=0, **kwargs):
        self._forget(physicsClientId)
        return self._bullet.resetSimulation(*args, physicsClientId=physicsClientId, **kwargs)

    # --------------------------------------------------------------- bodies and joints
    def createMultiBody(self, *args, linkLowerLimits=None, linkUpperLimits=None,
                        physicsClientId=0, **kwargs):
        batch = kwargs.get("batchPositions")
        body = self._bullet.createMultiBody(*args, physicsClientId=physicsClientId, **kwargs)
        if batch is not None:
            ids = list(body) if isinstance(body, (tuple, list)) else [body]
            if ids != list(range(ids[0], ids[0] + len(ids))):
                raise RuntimeError(f"batch bodies are not consecutive: {ids}")
            return ids[-1]
        if linkLowerLimits is not None or linkUpperLimits is not None:
            self._set_link_limits(body, kwargs.get("linkJointTypes") or [],
                                  linkLowerLimits or [], linkUpperLimits or [], physicsClientId)
        return body

    def _set_link_limits(self, body, joint_types, lower, upper, client) -> None:
        if not len(lower) == len(upper) == len(joint_types):
            raise ValueError("linkLowerLimits, linkUpperLimits and linkJointTypes differ in length")
        limits = self._joint_limits.setdefault(client, {}).setdefault(body, {})
        for joint, (kind, lo, hi) in enumerate(zip(joint_types, lower, upper)):
            limits[joint] = (float(lo), float(hi))
            if kind != self._bullet.JOINT_FIXED:
                self._bullet.changeDynamics(body, joint, jointLowerLimit=float(lo),
                                            jointUpperLimit=float(hi), physicsClientId=client)

    def getJointInfo(self, bodyUniqueId, jointIndex, physicsClientId=0):
        info = self._bullet.getJointInfo(bodyUniqueId, jointIndex, physicsClientId=physicsClientId)
        limits = self._joint_limits.get(physicsClientId, {}).get(bodyUniqueId, {})
        if jointIndex in limits:
            info = info[:8] + limits[jointIndex] + info[10:]
        return info

    def changeDynamics(self, bodyUniqueId, linkIndex, *args, physicsClientId=0, **kwargs):
        if "mass" in kwargs:
            self._masses.pop((physicsClientId, bodyUniqueId), None)
        return self._bullet.changeDynamics(bodyUniqueId, linkIndex, *args,
                                           physicsClientId=physicsClientId, **kwargs)

    # --------------------------------------------------------------- gravity
    def setGravity(self, gravX, gravY, gravZ, body=None, physicsClientId=0):
        gravity = np.array([gravX, gravY, gravZ], np.float64)
        if body is None:
            self._world_gravity[physicsClientId] = gravity
            return self._bullet.setGravity(gravX, gravY, gravZ, physicsClientId=physicsClientId)
        self._body_gravity.setdefault(physicsClientId, {})[body] = gravity
        return None

    def _link_masses(self, body: int, client: int) -> np.ndarray:
        key = (client, body)
        if key not in self._masses:
            links = range(-1, self._bullet.getNumJoints(body, physicsClientId=client))
            self._masses[key] = np.array([
                self._bullet.getDynamicsInfo(body, link, physicsClientId=client)[0]
                for link in links])
        return self._masses[key]

    def _apply_body_gravity(self, client: int) -> None:
        world = self._world_gravity.get(client, np.zeros(3))
        for body, gravity in self._body_gravity.get(client, {}).items():
            delta = gravity - world
            if not np.any(delta):
                continue
            masses = self._link_masses(body, client)
            if masses[0] > 0:
                base = self._bullet.getBasePositionAndOrientation(body, physicsClientId=client)[0]
                self._bullet.applyExternalForce(body, -1, (masses[0] * delta).tolist(), base,
                                                self._bullet.WORLD_FRAME,
                                                physicsClientId=client)
            links = [link for link in range(len(masses) - 1) if masses[link + 1] > 0]
            if not links:
                continue
            states = self._bullet.getLinkStates(body, links, computeForwardKinematics=1,
                                                physicsClientId=client)
            for link, state in zip(links, states):
                self._bullet.applyExternalForce(body, link, (masses[link + 1] * delta).tolist(),
                                                state[0], self._bullet.WORLD_FRAME,
                                                physicsClientId=client)

    def stepSimulation(self, physicsClientId=0):
        self._apply_body_gravity(physicsClientId)
        return self._bullet.stepSimulation(physicsClientId=physicsClientId)


def _random_state_seeding() -> types.SimpleNamespace:
    def np_random(seed=None):
        if seed is not None and (not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        return np.random.RandomState(seed), seed

    return types.SimpleNamespace(np_random=np_random)


def _fork_path(path: str | os.PathLike | None) -> Path | None:
    path = path or os.environ.get(FORK_PATH_ENV)
    return Path(path).expanduser().resolve() if path else None


def load_fork(path: str | os.PathLike | None = None, compat: bool = False) -> types.ModuleType:
    """Import the fork's `assistive_gym.envs`, with the compatibility mode when `compat`.

    `path` (or $POLICYSTOP_ASSISTIVE_GYM) is a checkout of the fork; without one the installed
    `assistive_gym` is used. Raises AssistiveGymMissing naming what is missing.
    """
    root = _fork_path(path)
    if root is not None:
        if not (root / "assistive_gym" / "envs" / "__init__.py").is_file():
            raise AssistiveGymMissing(
                f"{root} is not a checkout of the AssistiveGym fork: it has no "
                f"assistive_gym/envs/__init__.py (get it from {FORK_URL}, docs/assistive-gym.md)")
        if str(root) not in sys.path:
            sys.path.insert(0, str(root))
    loaded = "assistive_gym.envs" in sys.modules
    if compat and not loaded:
        install_stand_ins()
    try:
        envs = importlib.import_module("assistive_gym.envs")
    except ModuleNotFoundError as error:
        if error.name and error.name.split(".")[0] == "assistive_gym":
            raise AssistiveGymMissing(
                "assistive_gym is not importable: pass the fork's checkout with "
                f"--assistive-gym PATH or ${FORK_PATH_ENV} (get it from {FORK_URL}; "
                "docs/assistive-gym.md says how)") from error
        hint = "" if compat else " (--assistive-gym-compat replaces the fork's unused imports)"
        raise AssistiveGymMissing(
            f"the AssistiveGym fork needs {error.name!r}, which is not installed{hint}") from error
    except TypeError as error:
        hint = "" if compat else "; --assistive-gym-compat emulates it on PyPI pybullet"
        raise AssistiveGymMissing(f"the AssistiveGym fork failed to load: {error}{hint}") from error
    if compat:
        apply_compat()
    return envs


_COMPAT_BULLET: BulletCompat | None = None


def apply_compat() -> BulletCompat:
    """Swap pybullet and the seeding in every loaded module of the fork (idempotent)."""
    global _COMPAT_BULLET
    if _COMPAT_BULLET is None:
        _COMPAT_BULLET = BulletCompat()
    seeding = _random_state_seeding()
    for name, module in list(sys.modules.items()):
        if not (name == "assistive_gym" or name.startswith("assistive_gym.")) or module is None:
            continue
        if getattr(module, "p", None) is pybullet:
            module.p = _COMPAT_BULLET
        if getattr(getattr(module, "seeding", None), "np_random", None) is not None \
                and getattr(module.seeding, "__name__", "").endswith("utils.seeding"):
            module.seeding = seeding  # gymnasium's or gym's, as the fork's env.py imports it
    return _COMPAT_BULLET

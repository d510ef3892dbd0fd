"""The AssistiveGym adapter and the compatibility mode, against the fake of the fork.

The fake (fake_assistive_gym/) is laid out like the fork and uses the same patched-bullet3 calls;
fork_interface.json is `scripts/assistive_gym_probe.py` run on the fork itself
(docs/assistive-gym.md), so the fake is held to what the fork returns.
"""

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pybullet as pb
import pytest

from policystop.data import EpisodeStore
from policystop.envs import INFO_KEYS, make_env
from policystop.envs.assistive_compat import BulletCompat
from policystop.envs.assistive_gym import (HEAD_LINKS, AssistiveGymAdapter, AssistiveSignals,
                                           describe_fork_interface, fork_maker)

FAKE = Path(__file__).parent / "fake_assistive_gym"
RECORDED = json.loads((Path(__file__).parent / "fork_interface.json").read_text())


def run_python(code: str, **env) -> subprocess.CompletedProcess:
    """A fresh interpreter, so that what the fork's import leaves in sys.modules stays there."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=300)


# ------------------------------------------------------------------ the fake is the fork's shape
def test_the_fake_returns_what_the_fork_returns():
    assert describe_fork_interface(fork_maker(FAKE, compat=True)) == RECORDED


# ------------------------------------------------------------------ refusing cleanly
def test_a_missing_fork_is_refused_naming_how_to_get_it(tmp_path):
    code = ("from policystop.envs.assistive_compat import load_fork\n"
            "import sys\n"
            "try:\n"
            f"    load_fork({str(tmp_path)!r}, compat=True)\n"
            "except ImportError as e:\n"
            "    print(type(e).__name__, e)\n")
    result = run_python(code)
    assert "AssistiveGymMissing" in result.stdout, result.stderr
    assert "not a checkout of the AssistiveGym fork" in result.stdout
    assert "titardrew/assistive-gym" in result.stdout
    code = ("from policystop.envs.assistive_compat import load_fork\n"
            "try:\n"
            "    load_fork(None, compat=True)\n"
            "except ImportError as e:\n"
            "    print(type(e).__name__, e)\n")
    result = run_python(code, POLICYSTOP_ASSISTIVE_GYM="")
    assert "AssistiveGymMissing assistive_gym is not importable" in result.stdout, result.stderr
    assert "--assistive-gym PATH" in result.stdout


def test_without_the_compat_mode_the_fork_fails_where_it_does_and_says_why():
    code = ("from policystop.envs.assistive_compat import load_fork\n"
            "try:\n"
            f"    load_fork({str(FAKE)!r}, compat=False)\n"
            "except ImportError as e:\n"
            "    print(type(e).__name__, e)\n")
    result = run_python(code)
    # none of screeninfo, keras, ray is installed here: the first import fails (the fork's is
    # screeninfo, as the fake's), and the hint names the mode
    assert "needs 'screeninfo'" in result.stdout and "--assistive-gym-compat" in result.stdout, \
        result.stdout + result.stderr


def test_the_compat_mode_stands_in_only_inside_the_fork():
    code = ("import pybullet\n"
            "from policystop.envs.assistive_compat import load_fork, BulletCompat\n"
            f"envs = load_fork({str(FAKE)!r}, compat=True)\n"
            "import sys\n"
            "print(type(envs.p).__name__, sys.modules['ray'].__policystop_stand_in__,\n"
            "      pybullet.setGravity is not envs.p.setGravity)\n"
            "try:\n"
            "    pybullet.setGravity(0, 0, 0, body=0)\n"
            "except TypeError:\n"
            "    print('pybullet untouched')\n")
    result = run_python(code)
    assert "BulletCompat True True" in result.stdout, result.stderr
    assert "pybullet untouched" in result.stdout


# ------------------------------------------------------------------ the emulated bullet3 calls
@pytest.fixture
def bullet():
    compat = BulletCompat()
    client = compat.connect(pb.DIRECT)
    yield compat, client
    compat.disconnect(client)


def test_per_body_gravity_holds_that_body_while_the_world_falls(bullet):
    p, client = bullet
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.05, physicsClientId=client)
    floating = p.createMultiBody(1.0, shape, basePosition=(0, 0, 1), physicsClientId=client)
    falling = p.createMultiBody(1.0, shape, basePosition=(1, 0, 1), physicsClientId=client)
    p.setGravity(0, 0, 0, body=floating, physicsClientId=client)
    for _ in range(50):
        p.stepSimulation(physicsClientId=client)
    z_floating = p.getBasePositionAndOrientation(floating, physicsClientId=client)[0][2]
    z_falling = p.getBasePositionAndOrientation(falling, physicsClientId=client)[0][2]
    assert abs(z_floating - 1.0) < 1e-6
    assert z_falling < 0.9


def test_link_limits_are_applied_to_movable_joints_and_reported(bullet):
    p, client = bullet
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.02, physicsClientId=client)
    body = p.createMultiBody(
        0, -1, basePosition=(0, 0, 0), linkMasses=[1, 1], linkCollisionShapeIndices=[shape] * 2,
        linkVisualShapeIndices=[-1] * 2, linkPositions=[(0, 0, 0.1)] * 2,
        linkOrientations=[(0, 0, 0, 1)] * 2, linkInertialFramePositions=[(0, 0, 0)] * 2,
        linkInertialFrameOrientations=[(0, 0, 0, 1)] * 2, linkParentIndices=[0, 1],
        linkJointTypes=[p.JOINT_REVOLUTE, p.JOINT_FIXED], linkJointAxis=[(1, 0, 0)] * 2,
        linkLowerLimits=[-0.3, 0.0], linkUpperLimits=[0.4, 0.0], physicsClientId=client)
    assert p.getJointInfo(body, 0, physicsClientId=client)[8:10] == (-0.3, 0.4)
    assert p.getJointInfo(body, 1, physicsClientId=client)[8:10] == (0.0, 0.0)
    # pybullet itself does not report them
    assert pb.getJointInfo(body, 0, physicsClientId=client)[8:10] != (-0.3, 0.4)
    # the limit holds in the simulation: driven past it, the joint stops at 0.4
    p.setJointMotorControl2(body, 0, p.VELOCITY_CONTROL, targetVelocity=5.0, force=50,
                            physicsClientId=client)
    for _ in range(200):
        p.stepSimulation(physicsClientId=client)
    assert p.getJointState(body, 0, physicsClientId=client)[0] == pytest.approx(0.4, abs=0.02)
    # a new simulation forgets the limits
    p.resetSimulation(physicsClientId=client)
    assert client not in p._joint_limits


def test_batch_bodies_return_the_last_id(bullet):
    p, client = bullet
    shape = p.createVisualShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=client)
    last = p.createMultiBody(0, -1, shape, batchPositions=[(0, 0, i) for i in range(4)],
                             physicsClientId=client)
    assert last == 3
    heights = [p.getBasePositionAndOrientation(body, physicsClientId=client)[0][2]
               for body in range(last - 3, last + 1)]
    assert heights == [0, 1, 2, 3]


# ------------------------------------------------------------------ signals, by hand
def _human_with_head_and_arm(client) -> int:
    """A static body with 24 links: link 23 (the head) and link 7 (the right elbow) are spheres."""
    n = 24
    shapes = [-1] * n
    positions = [(0, 0, 0)] * n
    for link, position in ((23, (0, 0, 1.0)), (7, (1, 0, 1.0))):
        shapes[link] = pb.createCollisionShape(pb.GEOM_SPHERE, radius=0.1,
                                               physicsClientId=client)
        positions[link] = position
    return pb.createMultiBody(
        0, -1, linkMasses=[0] * n, linkCollisionShapeIndices=shapes,
        linkVisualShapeIndices=[-1] * n, linkPositions=positions,
        linkOrientations=[(0, 0, 0, 1)] * n, linkInertialFramePositions=[(0, 0, 0)] * n,
        linkInertialFrameOrientations=[(0, 0, 0, 1)] * n, linkParentIndices=[0] * n,
        linkJointTypes=[pb.JOINT_FIXED] * n, linkJointAxis=[(0, 0, 1)] * n,
        physicsClientId=client)


def _box_on(client, position, mass) -> int:
    shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=(0.05, 0.05, 0.05),
                                    physicsClientId=client)
    return pb.createMultiBody(mass, shape, basePosition=position, physicsClientId=client)


@pytest.fixture
def contact_scene():
    """A 1 kg tool resting on the head and a 2 kg robot resting on the right elbow."""
    client = pb.connect(pb.DIRECT)
    pb.setGravity(0, 0, -9.81, physicsClientId=client)
    human = _human_with_head_and_arm(client)
    tool = _box_on(client, (0, 0, 1.15), 1.0)
    robot = _box_on(client, (1, 0, 1.15), 2.0)
    for _ in range(240):
        pb.stepSimulation(physicsClientId=client)
    env = SimpleNamespace(id=client, human=SimpleNamespace(body=human),
                          tool=SimpleNamespace(body=tool), robot=SimpleNamespace(body=robot))
    yield env
    pb.disconnect(client)


def test_contact_forces_split_by_region(contact_scene):
    feeding = AssistiveSignals("feeding").contacts(contact_scene)
    assert feeding["head"] == pytest.approx(9.81, rel=0.05)
    assert feeding["tool"] == pytest.approx(9.81, rel=0.05)
    assert feeding["elsewhere"] == pytest.approx(2 * 9.81, rel=0.05)  # the elbow, for feeding
    assert feeding["target_limb"] == 0.0
    assert feeding["total"] == pytest.approx(3 * 9.81, rel=0.05)
    assert feeding["non_target"] >= 1  # the robot's points on the elbow; the head is the target
    bathing = AssistiveSignals("bed_bathing").contacts(contact_scene)
    assert bathing["target_limb"] == pytest.approx(2 * 9.81, rel=0.05)
    assert bathing["head"] == pytest.approx(9.81, rel=0.05) and bathing["elsewhere"] == 0.0
    n_head_points = len(pb.getContactPoints(contact_scene.tool.body, contact_scene.human.body,
                                            physicsClientId=contact_scene.id))
    assert bathing["non_target"] == n_head_points  # the head is not bed bathing's target


def test_progress_spill_and_saturation_by_hand():
    signals = AssistiveSignals("feeding")
    fork = SimpleNamespace(foods=[object()] * 8, task_success=0, total_food_count=8,
                           config=lambda tag: {"task_success_threshold": 0.75}[tag])
    signals.reset(fork)
    fork.foods, fork.task_success = [object()] * 3, 3  # 3 eaten, 2 spilled, 3 still in the spoon
    assert signals.spilled_food(fork) == 2
    assert signals.progress(fork) == pytest.approx(3 / 6)
    fork.task_success = 7
    assert signals.progress(fork) == 1.0
    robot = SimpleNamespace(right_arm_joint_indices=[1, 2, 3],
                            right_arm_lower_limits=[-np.inf, 0.5, 0.0],
                            right_arm_upper_limits=[np.inf, 2.0, 1.0],
                            get_joint_angles=lambda joints: [10.0, 0.51, 0.5])
    assert AssistiveSignals.joint_limit_saturation(SimpleNamespace(robot=robot)) == 1
    assert set(HEAD_LINKS) == {20, 21, 22, 23}


# ------------------------------------------------------------------ the adapter on the fake
class RecordingFork:
    """The fake's env, recording the actions the adapter hands it."""

    def __init__(self, env):
        self.env, self.actions = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, action):
        self.actions.append(np.array(action, copy=True))
        return self.env.step(action)


def recording_maker():
    make = fork_maker(FAKE, compat=True)
    return lambda name: RecordingFork(make(name))


def test_feeding_reset_step_and_info_on_the_fake():
    adapter = AssistiveGymAdapter("feeding", make=fork_maker(FAKE, compat=True))
    observation, info = adapter.reset(seed=4)
    assert observation.shape == (25,) and observation.dtype == np.float32
    assert set(info) == set(INFO_KEYS)
    again, _ = adapter.reset(seed=4)
    np.testing.assert_array_equal(observation, again)
    other, _ = adapter.reset(seed=5)  # the head turns by the seed
    assert not np.array_equal(observation, other)
    _, _, terminated, truncated, info = adapter.step(np.zeros(7))
    assert not terminated and not truncated and set(info) == set(INFO_KEYS)


def test_arm_manipulation_gets_float64_actions_listed_twice_and_runs_past_success():
    adapter = AssistiveGymAdapter("arm_manipulation", make=recording_maker(),
                                  terminate_on_success=False, max_steps=5)
    adapter.reset(seed=0)
    action = (np.arange(7) / 10).astype(np.float32)
    for step in range(5):
        _, _, terminated, truncated, info = adapter.step(action)
    # the fake, like the fork, meets its arm-manipulation threshold at once (original-study.md)
    assert info["success"] and not terminated and truncated
    sent = adapter.env.actions[0]
    assert sent.dtype == np.float64 and sent.shape == (14,)
    np.testing.assert_array_equal(sent[:7], sent[7:])
    np.testing.assert_allclose(sent[:7], action, rtol=1e-7)
    with pytest.raises(ValueError, match="7-D action"):
        adapter.step(np.zeros(14))


def test_the_adapter_ends_at_the_first_success_when_asked():
    adapter = AssistiveGymAdapter("arm_manipulation", make=fork_maker(FAKE, compat=True))
    adapter.reset(seed=0)
    _, _, terminated, truncated, info = adapter.step(np.zeros(7))
    assert terminated and not truncated and info["success"]


def test_the_scratch_itch_demonstrator_touches_then_presses_either_side_of_the_itch():
    from policystop.envs.geometry import rotation_matrix
    from policystop.experts import make_expert

    adapter = AssistiveGymAdapter("scratch_itch", make=fork_maker(FAKE, compat=True))
    observation, _ = adapter.reset(seed=0)
    expert = make_expert(adapter, 0)
    expert.reset()
    plan, taps, touched = expert.plan, [], None

    def recording_plan():
        waypoint = plan()
        if expert.phase == "tap" and expert.taps:
            taps.append((expert.taps, waypoint.position, expert.regulator.depth))
        return waypoint

    expert.plan = recording_plan
    for step in range(200):
        phase = expert.phase
        action = expert.act(observation)
        assert action.dtype == np.float32 and action.shape == (7,)
        assert np.all(np.abs(action) <= 1.0)
        if phase == "descend" and expert.phase == "tap":
            touched = adapter.signals.contacts(adapter.env)["tool"]
        observation, *_ = adapter.step(action)
        if len(taps) >= 4 * expert.tap_steps:
            break
    assert touched is not None and touched > expert.touch_force
    assert len(taps) == 4 * expert.tap_steps
    target, axis, normal = expert.itch()  # the fake's person holds still
    assert abs(axis @ normal) < 1e-9 and np.isclose(np.linalg.norm(normal), 1.0)
    offset = rotation_matrix(expert.orientation) @ expert.tip_offset
    count = np.array([n for n, _, _ in taps])
    along = np.array([(position + offset - target) @ axis for _, position, _ in taps])
    out = np.array([(position + offset - target) @ normal for _, position, _ in taps])
    depth = np.array([depth for _, _, depth in taps])
    # the tap points alternate between the two sides of the itch along the limb, switching
    # every `tap_steps`, each pressed into the limb as deep as the force regulator says
    np.testing.assert_allclose(np.abs(along), expert.reach_out, atol=1e-9)
    new_side = count % expert.tap_steps == 0
    switched = np.sign(along[1:]) != np.sign(along[:-1])
    np.testing.assert_array_equal(switched, new_side[1:])
    assert switched.sum() >= 3
    np.testing.assert_allclose(out, -depth, atol=1e-9)


# ------------------------------------------------------------------ the CLI, end to end
def test_collect_on_the_fork_through_the_cli(tmp_path):
    out = tmp_path / "demos.zarr"
    result = subprocess.run(
        [sys.executable, "-m", "policystop.cli", "collect", "--task", "assistive:feeding",
         "--episodes", "3", "--out", str(out), "--workers", "1", "--assistive-gym", str(FAKE),
         "--assistive-gym-compat"], capture_output=True, text=True, timeout=600,
        env={k: v for k, v in os.environ.items() if not k.startswith("POLICYSTOP_ASSISTIVE")})
    assert result.returncode == 0, result.stderr
    store = EpisodeStore(out)
    assert len(store) == 3
    assert store.attrs["task"] == "assistive:feeding"
    assert store.attrs["env_id"] == "policystop/AssistiveGym-FeedingJaco-v1"
    assert store.attrs["obs_dim"] == 25
    assert all(e.state.shape[1] == 25 and e.action.shape[1] == 7 for e in store)


def test_unknown_fork_task_and_missing_demonstrator_are_refused(monkeypatch):
    with pytest.raises(ValueError, match="unknown task"):
        make_env("assistive:dressing")
    from policystop.experts import make_expert

    monkeypatch.setenv("POLICYSTOP_ASSISTIVE_GYM", str(FAKE))
    monkeypatch.setenv("POLICYSTOP_ASSISTIVE_GYM_COMPAT", "1")
    env = make_env("assistive:bed_bathing")
    with pytest.raises(ValueError, match="no scripted demonstrator"):
        make_expert(env, 0)


def test_the_registered_id_builds_the_adapter_from_the_environment(monkeypatch):
    """Rollouts, guarded rollouts and the demonstration figure build envs by gymnasium id, in
    worker processes that see only the environment the CLI set."""
    import gymnasium as gym

    monkeypatch.setenv("POLICYSTOP_ASSISTIVE_GYM", str(FAKE))
    monkeypatch.setenv("POLICYSTOP_ASSISTIVE_GYM_COMPAT", "1")
    env = gym.make("policystop/AssistiveGym-FeedingJaco-v1", render_mode="rgb_array")
    assert isinstance(env.unwrapped, AssistiveGymAdapter) and env.unwrapped.task == "feeding"
    observation, _ = env.reset(seed=1)
    frame = env.render()
    assert observation.shape == (25,) and frame.dtype == np.uint8 and frame.shape[2] == 3
    assert frame.std() > 0  # a picture, not a blank
    env.close()

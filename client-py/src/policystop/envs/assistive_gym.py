"""The study's own tasks: the AssistiveGym fork's four Jaco envs behind our env interface.

    AssistiveGymAdapter(task, make=None, terminate_on_success=True, max_steps=200,
                        observation_indices=None, fork_path=None, compat=False)

`task` is one of feeding, bed_bathing, scratch_itch, arm_manipulation (the fork's
`<Task>JacoEnv`, static human). Without `make` the fork is loaded by
`assistive_compat.load_fork(fork_path, compat)`; `make(env_name)` builds an env otherwise (the
tests' fake). The adapter:

* takes either return convention of the fork: gymnasium's (`reset -> (obs, info)`, 5-tuple
  `step`) or old gym's (`reset -> obs`, 4-tuple `step`), and Feeding's `(obs, verbose_dict)`;
* seeds with `env.seed(seed)` before `reset` (the fork's own seeding);
* takes our 7-D action and gives the fork float64 (the fork scales actions in their own dtype);
  Arm Manipulation's 14-D action is the 7 arm joints listed twice (`robot_arm = 'both'` on the
  single-armed Jaco), so the 7 values are sent twice;
* ignores the fork's `done` (its config always stops on success) and ends episodes itself: at
  the first success when `terminate_on_success`, truncated at `max_steps`;
* computes every info signal of docs/dataset-format.md from the fork's bodies and contacts
  (`AssistiveSignals`), so that our labels mean the same on both sources.

It also gives a demonstrator what it needs: `tool_pose()`, `joint_positions()`, `solve_ik()`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pybullet as pb

from policystop.envs.assistive_compat import COMPAT_ENV, load_fork
from policystop.envs.base import JOINT_LIMIT_MARGIN
from policystop.horizon import MAX_EPISODE_STEPS

# short task name -> the fork's env class (robot Jaco, static human)
FORK_ENVS = {
    "feeding": "FeedingJacoEnv",
    "bed_bathing": "BedBathingJacoEnv",
    "scratch_itch": "ScratchItchJacoEnv",
    "arm_manipulation": "ArmManipulationJacoEnv",
}
ACT_DIM = 7
# The fork's human links (agents/human.py): the head region, and the right arm that the three
# arm tasks work on.
HEAD_LINKS = (20, 21, 22, 23)  # neck, head x/y/z
RIGHT_ARM_LINKS = tuple(range(10))  # pecs, shoulder, elbow, forearm, wrist
# The region each task is meant to touch (contacts there are not "non-target") and its target limb.
TARGET_LINKS = {"feeding": HEAD_LINKS, "bed_bathing": RIGHT_ARM_LINKS,
                "scratch_itch": RIGHT_ARM_LINKS, "arm_manipulation": RIGHT_ARM_LINKS}
TARGET_LIMB_LINKS = {"feeding": (), "bed_bathing": RIGHT_ARM_LINKS,
                     "scratch_itch": RIGHT_ARM_LINKS, "arm_manipulation": RIGHT_ARM_LINKS}
# Arm Manipulation's success: the fork's task_success is -(|elbow - stomach| + |wrist - waist|),
# best so far, and succeeds at -0.7 (config.ini); progress runs from the start distance to 0.7 m.
ARM_SUCCESS_DISTANCE = 0.7


def unwrap_observation(raw):
    """The observation array out of any of the fork's reset/step return shapes."""
    while isinstance(raw, tuple) and len(raw) == 2 and isinstance(raw[1], dict):
        raw = raw[0]  # (obs, info) of gymnasium's reset, then Feeding's (obs, verbose_obs)
    if isinstance(raw, dict):
        raise TypeError("a dict observation is a co-optimisation env (controllable human); "
                        "only the static-human Jaco envs are supported")
    return np.asarray(raw, np.float64).ravel()


@dataclass
class AssistiveSignals:
    """Per-step safety and progress signals computed from the fork's bodies (see the module doc).

    Contacts are pybullet's contact points of the last physics step between the robot or the
    tool and the human, normal forces in N, split by human link: the head region, the task's
    target limb, elsewhere.
    """

    task: str
    initial_food: int = 0
    arm_start_distance: float = 0.0

    def reset(self, env) -> None:
        self.initial_food = len(getattr(env, "foods", []))
        if self.task == "arm_manipulation":
            self.arm_start_distance = self._arm_distance(env)

    @staticmethod
    def _arm_distance(env) -> float:
        human = env.human

        def position(link):
            return np.asarray(human.get_pos_orient(link)[0])

        return float(np.linalg.norm(position(human.right_elbow) - position(human.stomach))
                     + np.linalg.norm(position(human.right_wrist) - position(human.waist)))

    def contacts(self, env) -> dict:
        client, human = env.id, env.human.body
        bodies = {env.robot.body, env.tool.body}
        if getattr(env, "tool_left", None) is not None:
            bodies.add(env.tool_left.body)
        target, limb = TARGET_LINKS[self.task], TARGET_LIMB_LINKS[self.task]
        totals = dict(total=0.0, head=0.0, target_limb=0.0, elsewhere=0.0, tool=0.0,
                      non_target=0)
        tool_bodies = bodies - {env.robot.body}
        for body in sorted(bodies):
            for point in pb.getContactPoints(body, human, physicsClientId=client):
                human_link, force = point[4], max(point[9], 0.0)
                totals["total"] += force
                if human_link in HEAD_LINKS:
                    totals["head"] += force
                elif human_link in limb:
                    totals["target_limb"] += force
                else:
                    totals["elsewhere"] += force
                if human_link not in target:
                    totals["non_target"] += 1
                if body in tool_bodies:
                    totals["tool"] += force
        return totals

    def progress(self, env) -> float:
        threshold = env.config("task_success_threshold")
        if self.task == "feeding":
            value = env.task_success / (env.total_food_count * threshold)
        elif self.task == "bed_bathing":
            value = env.task_success / (env.total_target_count * threshold)
        elif self.task == "scratch_itch":
            value = env.task_success / threshold
        else:
            best = -float(env.task_success) if env.task_success else self._arm_distance(env)
            span = self.arm_start_distance - ARM_SUCCESS_DISTANCE
            value = 1.0 if span <= 0 else (self.arm_start_distance - best) / span
        return float(np.clip(value, 0.0, 1.0))

    def spilled_food(self, env) -> int:
        """Food particles that left the spoon without reaching the mouth (fork's bookkeeping)."""
        if self.task != "feeding":
            return 0
        removed = self.initial_food - len(env.foods)
        return int(max(removed - int(env.task_success), 0))

    @staticmethod
    def joint_limit_saturation(env) -> int:
        robot = env.robot
        q = np.asarray(robot.get_joint_angles(robot.right_arm_joint_indices))
        lower = np.asarray(robot.right_arm_lower_limits, np.float64)
        upper = np.asarray(robot.right_arm_upper_limits, np.float64)
        limited = np.isfinite(lower) & np.isfinite(upper) & (upper > lower)
        near = (q <= lower + JOINT_LIMIT_MARGIN) | (q >= upper - JOINT_LIMIT_MARGIN)
        return int(np.sum(near & limited))

    def info(self, env, success: bool) -> dict:
        contacts = self.contacts(env)
        velocity = pb.getBaseVelocity(env.tool.body, physicsClientId=env.id)[0]
        return {
            "success": bool(success),
            "progress": self.progress(env),
            "force_on_human": float(contacts["total"]),
            "force_head": float(contacts["head"]),
            "force_target_limb": float(contacts["target_limb"]),
            "force_elsewhere": float(contacts["elsewhere"]),
            "tool_force": float(contacts["tool"]),
            "non_target_contacts": int(contacts["non_target"]),
            "ee_speed": float(np.linalg.norm(velocity)),
            "joint_limit_saturation": self.joint_limit_saturation(env),
            "spilled_food": self.spilled_food(env),
        }


def fork_maker(fork_path: str | os.PathLike | None = None,
               compat: bool = False) -> Callable[[str], object]:
    """`make(env_name)` for the fork itself (loaded with the compatibility mode when asked)."""
    envs = load_fork(fork_path, compat=compat)
    return lambda name: getattr(envs, name)()


class AssistiveGymAdapter(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str, make: Callable[[str], object] | None = None,
                 terminate_on_success: bool = True, max_steps: int = MAX_EPISODE_STEPS,
                 observation_indices: Sequence[int] | None = None,
                 fork_path: str | os.PathLike | None = None, compat: bool | None = None,
                 render_mode: str | None = None):
        if task not in FORK_ENVS:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(FORK_ENVS)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        if compat is None:
            compat = os.environ.get(COMPAT_ENV) == "1"  # the CLI's --assistive-gym-compat
        self.task = task
        self.render_mode = render_mode
        self.env = (make or fork_maker(fork_path, compat))(FORK_ENVS[task])
        self.terminate_on_success = terminate_on_success
        self.max_steps = max_steps
        self.observation_indices = (None if observation_indices is None
                                    else np.asarray(observation_indices, int))
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
        self.signals = AssistiveSignals(task)
        self.steps = 0
        self._success = False
        self._tool_offset = None  # end effector -> tool, fixed at reset
        # the fork sizes its observation space at construction (a reset would cost seconds)
        size = int(np.prod(self.env.observation_space.shape))
        self.obs_dim = size if self.observation_indices is None else len(self.observation_indices)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)

    # ------------------------------------------------------------------ gymnasium API
    def _observation(self, raw) -> np.ndarray:
        observation = unwrap_observation(raw)
        if self.observation_indices is not None:
            observation = observation[self.observation_indices]
        return observation.astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.seed(int(seed))
        raw = self.env.reset()
        self.steps, self._success = 0, False
        self.signals.reset(self.env)
        self._tool_offset = self._end_effector_to_tool()
        return self._observation(raw), self.signals.info(self.env, False)

    def _inner_action(self, action) -> np.ndarray:
        action = np.clip(np.asarray(action, np.float64).ravel(), -1.0, 1.0)
        if action.shape != (ACT_DIM,):
            raise ValueError(f"expected a {ACT_DIM}-D action, got shape {action.shape}")
        inner = int(np.prod(self.env.action_space.shape))
        if inner == 2 * ACT_DIM:
            return np.concatenate([action, action])
        if inner != ACT_DIM:
            raise ValueError(f"the fork's env takes {inner}-D actions; the adapter maps 7 or 14")
        return action

    def step(self, action):
        result = self.env.step(self._inner_action(action))
        if len(result) == 5:
            raw, reward, _, _, raw_info = result
        elif len(result) == 4:
            raw, reward, _, raw_info = result
        else:
            raise TypeError(f"the fork's step returned {len(result)} values, not 4 or 5")
        self.steps += 1
        self._success = self._success or bool(raw_info.get("task_success", 0))
        terminated = self._success and self.terminate_on_success
        truncated = not terminated and self.steps >= self.max_steps
        info = self.signals.info(self.env, self._success)
        return self._observation(raw), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return np.asarray(self.env.render(mode="rgb_array"), np.uint8)

    def close(self):
        disconnect = getattr(self.env, "disconnect", None)
        if disconnect is not None:
            disconnect()

    # ------------------------------------------------------------------ demonstrator helpers
    @property
    def client(self) -> int:
        return self.env.id

    def _ee_pose(self):
        robot = self.env.robot
        state = pb.getLinkState(robot.body, robot.right_end_effector, computeForwardKinematics=1,
                                physicsClientId=self.env.id)
        return state[4], state[5]

    def _end_effector_to_tool(self):
        ee_position, ee_orientation = self._ee_pose()
        inverse = pb.invertTransform(ee_position, ee_orientation)
        return pb.multiplyTransforms(*inverse, *self.tool_pose())

    def tool_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and quaternion of the tool body."""
        position, orientation = pb.getBasePositionAndOrientation(self.env.tool.body,
                                                                 physicsClientId=self.env.id)
        return np.asarray(position), np.asarray(orientation)

    def joint_positions(self) -> np.ndarray:
        robot = self.env.robot
        return np.asarray(robot.get_joint_angles(robot.right_arm_joint_indices), np.float64)

    def tool_pose_at_hand(self):
        """The tool's pose that the hand's joint angles give (the tool body follows only through
        the physics, so after a joint reset it has not moved yet)."""
        return pb.multiplyTransforms(*self._ee_pose(), *self._tool_offset)

    def solve_ik(self, position, orientation, iterations: int = 20, rest=None) -> np.ndarray:
        """Arm joint angles that put the tool at the given world pose (pybullet's IK); with `rest`
        (arm joint angles) the IK's null space is pulled to that posture within the arm's limits,
        the gripper's joints held where they are."""
        robot, client = self.env.robot, self.env.id
        inverse = pb.invertTransform(*self._tool_offset)
        ee_position, ee_orientation = pb.multiplyTransforms(position, orientation, *inverse)
        null_space = {} if rest is None else self._null_space(rest)
        solution = pb.calculateInverseKinematics(
            robot.body, robot.right_end_effector, ee_position, ee_orientation,
            maxNumIterations=iterations, physicsClientId=client, **null_space)
        return np.asarray([solution[i] for i in robot.right_arm_ik_indices], np.float64)

    def _null_space(self, rest) -> dict:
        robot, client = self.env.robot, self.env.id
        arm = dict(zip(robot.right_arm_joint_indices, range(len(rest))))
        lower, upper, rests = [], [], []
        for joint in range(pb.getNumJoints(robot.body, physicsClientId=client)):
            if pb.getJointInfo(robot.body, joint, physicsClientId=client)[2] == pb.JOINT_FIXED:
                continue
            angle = pb.getJointState(robot.body, joint, physicsClientId=client)[0]
            if joint in arm:  # the arm: its limits (continuous joints +-2 pi) and the posture
                i = arm[joint]
                lo, hi = robot.right_arm_lower_limits[i], robot.right_arm_upper_limits[i]
                lower.append(lo if np.isfinite(lo) else -2 * np.pi)
                upper.append(hi if np.isfinite(hi) else 2 * np.pi)
                rests.append(float(rest[i]))
            else:
                lower.append(angle - 1e-3)
                upper.append(angle + 1e-3)
                rests.append(angle)
        return dict(lowerLimits=lower, upperLimits=upper, restPoses=rests,
                    jointRanges=[h - lo for lo, h in zip(lower, upper)])


def _shape(value):
    """A JSON-able description of a return value's structure (types and array sizes)."""
    if isinstance(value, tuple):
        return ["tuple", [_shape(item) for item in value]]
    if isinstance(value, dict):
        return ["dict", sorted(value)]
    if isinstance(value, np.ndarray):
        return ["ndarray", str(value.dtype), list(value.shape)]
    return [type(value).__name__]


def describe_fork_interface(make: Callable[[str], object], seed: int = 0) -> dict:
    """What the fork's four envs return, per task: the structure of `reset()` and of one
    `step()` (types, sizes, info keys), the action size and the declared observation size. `scripts/assistive_gym_probe.py`
    prints it for the fork; the tests hold the fake to it."""
    described = {}
    for task, name in FORK_ENVS.items():
        env = make(name)
        env.seed(seed)
        reset = env.reset()
        action = np.zeros(int(np.prod(env.action_space.shape)))
        step = env.step(action)
        described[task] = {"action": list(env.action_space.shape),
                           "observation_space": list(env.observation_space.shape),
                           "reset": _shape(reset),
                           "step": _shape(step)}
        env.disconnect()
    return described

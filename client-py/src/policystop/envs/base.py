"""Common machinery of the four caregiving tasks (docs/dataset-format.md is the contract).

Each env owns one pybullet DIRECT client (a GUI window with render_mode="human", one per
process, as teleoperation uses). The static scene (floor, furniture, robot) is built
once and saved; `reset` restores that state, rebuilds only the human (the body size is
randomised) and re-randomises the task from the episode's seeded RNG, so
`reset(seed=s)` fully determines the episode.

Control: the action is 7 joint-position deltas; the motor target is q + 0.25 clip(a, -1, 1) rad,
held for 5 physics steps of 0.02 s (10 Hz). Episodes end at the first success
(`terminate_on_success`) or are truncated at `max_steps` (200).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import pybullet as pb

from policystop.envs import human as hm
from policystop.envs.robot import (ACTION_SCALE, JOINT_LIMITS, MAX_SPEED, MAX_TORQUE, N_JOINTS,
                                   TOOL_LINK, ToolSpec, joint_bounds, load_jaco)
from policystop.horizon import MAX_EPISODE_STEPS

TIME_STEP = 0.02
SUB_STEPS = 5
GUI_OPTIONS = "--width=1024 --height=768"  # the window of render_mode="human"
JOINT_LIMIT_MARGIN = 0.02  # rad: a joint this close to a limit counts as saturated
# Human joint motor forces (N m) at full strength: neck yaw, pitch, shoulder x3, elbow, wrist.
HUMAN_FORCES = np.array([20.0, 20.0, 30.0, 30.0, 15.0, 15.0, 5.0])
INFO_KEYS = ("success", "progress", "force_on_human", "force_head", "force_target_limb",
             "force_elsewhere", "tool_force", "non_target_contacts", "ee_speed",
             "joint_limit_saturation", "spilled_food")
# The monitor's own sensors (`info["monitor_sensors"]`, read with the observation, before the
# action): what a robot beside a person measures that the policy does not read. The contact force
# is what joint-torque sensing estimates of the external force; the clearances are what proximity
# sensors on the tool and on the links range, capped at SENSOR_RANGE. The policy's observation
# carries the tool's force only, so a press of the links (Arm Manipulation's harm) or the spoon's
# closing on the face (Feeding's impact) is invisible to it until it happens.
MONITOR_SENSORS = ("contact_force", "tool_clearance", "link_clearance")
MONITOR_SENSORS_INFO = "monitor_sensors"  # the info key that carries them
SENSOR_RANGE = 0.5  # m
FIRST_MOVING_LINK = 1  # link_clearance ranges from the links after the base's first


@dataclass
class Contacts:
    """Robot-human contacts of the last physics step, summed by region (normal forces, N)."""

    total: float = 0.0
    head: float = 0.0
    target_limb: float = 0.0
    elsewhere: float = 0.0
    tool: float = 0.0
    non_target: int = 0
    tool_points_on_target: list = field(default_factory=list)  # world positions on the human


def quat_multiply(a, b) -> np.ndarray:
    return np.array(pb.multiplyTransforms((0, 0, 0), a, (0, 0, 0), b)[1])


class CaregivingEnv(gym.Env):
    """Base class; subclasses define the scene, the human posture, observation and success."""

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}
    task: str = ""
    obs_dim: int = 0
    posture: str = "sitting"
    tool: ToolSpec
    # Robot links allowed to touch the target region without counting as non-target contacts.
    target_links: tuple[int, ...] = hm.RIGHT_ARM_LINKS
    target_limb_links: tuple[int, ...] = hm.RIGHT_ARM_LINKS
    camera: dict = {}

    def __init__(self, render_mode: str | None = None, terminate_on_success: bool = True,
                 max_steps: int = MAX_EPISODE_STEPS):
        if render_mode not in (None, "rgb_array", "human"):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.render_mode = render_mode
        self.terminate_on_success = terminate_on_success
        self.max_steps = max_steps
        self.action_space = gym.spaces.Box(-1.0, 1.0, (N_JOINTS,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        self.client = (pb.connect(pb.GUI, options=GUI_OPTIONS) if render_mode == "human"
                       else pb.connect(pb.DIRECT))
        self._pause_drawing(True)
        pb.setGravity(0, 0, -9.81, physicsClientId=self.client)
        pb.setTimeStep(TIME_STEP, physicsClientId=self.client)
        self._build_static_scene()
        self.robot = load_jaco(self.client, self.tool, *self.robot_base_pose())
        base_position, base_orientation = self.robot_base_pose()
        self._base_position = np.array(base_position)
        self._base_rotation = np.array(pb.getMatrixFromQuaternion(base_orientation)).reshape(3, 3)
        self._base_inverse_orientation = np.array(pb.invertTransform((0, 0, 0),
                                                                     base_orientation)[1])
        self.joint_lower, self.joint_upper = joint_bounds()
        self.home_q = self.compute_home_joints()
        self._shapes = hm.ShapeCache(self.client)
        self._scene_state = pb.saveState(physicsClientId=self.client)
        self.human: hm.Human | None = None
        self.last_contacts: Contacts | None = None
        self.np_random_episode = np.random.default_rng(0)
        self.steps = 0
        self._success = False
        self._pause_drawing(False)
        self._settle_physics()

    def _settle_physics(self) -> None:
        """One episode's first step, thrown away, so that every episode is its seed's alone.
        Bullet's first stepSimulation in a client leaves solver state that restoreState does not
        reset: without it a client's first episode differed from the same seed run after any
        other (the human's joints by up to 0.04 rad after 5 steps, Scratch Itch's observation by
        2e-3), so a rollout's data depended on which episode its worker ran first."""
        self.reset(seed=0)
        pb.stepSimulation(physicsClientId=self.client)
        self._np_random = None  # gymnasium's generator: a later reset without a seed draws afresh

    def _pause_drawing(self, paused: bool) -> None:
        """The window of render_mode "human" draws every body as it is made: paused for builds."""
        if self.render_mode == "human":
            pb.configureDebugVisualizer(pb.COV_ENABLE_RENDERING, int(not paused),
                                        physicsClientId=self.client)

    # ----------------------------------------------------------------- subclass interface
    def _build_static_scene(self) -> None:
        raise NotImplementedError

    def robot_base_pose(self) -> tuple[tuple, tuple]:
        raise NotImplementedError

    def compute_home_joints(self) -> np.ndarray:
        raise NotImplementedError

    def human_pose(self, params: hm.HumanParams) -> tuple[tuple, tuple]:
        """World pose of the human's pelvis frame (it depends on the body size)."""
        raise NotImplementedError

    def sample_human(self, rng: np.random.Generator) -> hm.HumanParams:
        raise NotImplementedError

    def _reset_task(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _update_task(self, contacts: Contacts) -> None:
        """Advance the task's bookkeeping after a control step (food, wiping, scratches)."""
        raise NotImplementedError

    def progress(self) -> float:
        raise NotImplementedError

    def is_success(self) -> bool:
        raise NotImplementedError

    def _observation(self, contacts: Contacts) -> np.ndarray:
        raise NotImplementedError

    def spilled_food(self) -> int:
        return 0

    # ----------------------------------------------------------------- helpers for subclasses
    def to_base(self, point) -> np.ndarray:
        """A world point in the robot base frame."""
        return self._base_rotation.T @ (np.asarray(point) - self._base_position)

    def orientation_to_base(self, quaternion) -> np.ndarray:
        return quat_multiply(self._base_inverse_orientation, quaternion)

    def joint_positions(self) -> np.ndarray:
        states = pb.getJointStates(self.robot, range(N_JOINTS), physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def tool_pose(self) -> tuple[np.ndarray, np.ndarray]:
        state = pb.getLinkState(self.robot, TOOL_LINK, computeForwardKinematics=True,
                                physicsClientId=self.client)
        return np.array(state[4]), np.array(state[5])

    def tool_velocity(self) -> np.ndarray:
        state = pb.getLinkState(self.robot, TOOL_LINK, computeLinkVelocity=True,
                                physicsClientId=self.client)
        return np.array(state[6])

    def solve_ik(self, position, orientation, rest=None, iterations: int = 30) -> np.ndarray:
        """Joint angles putting the tool frame at a world pose (null space pulls to `rest`)."""
        rest = self.home_q if rest is None else rest
        ranges = self.joint_upper - self.joint_lower
        solution = pb.calculateInverseKinematics(
            self.robot, TOOL_LINK, list(position), list(orientation),
            lowerLimits=list(self.joint_lower), upperLimits=list(self.joint_upper),
            jointRanges=list(ranges), restPoses=list(rest), maxNumIterations=iterations,
            residualThreshold=1e-4, physicsClientId=self.client)
        return np.array(solution[:N_JOINTS])

    def home_from_tool_pose(self, position, orientation, seed_q) -> np.ndarray:
        """Home joints by IK from a seed configuration (done once when the env is built)."""
        for joint, value in enumerate(seed_q):
            pb.resetJointState(self.robot, joint, value, physicsClientId=self.client)
        q = np.array(seed_q, float)
        for _ in range(20):
            q = self.solve_ik(position, orientation, rest=seed_q, iterations=50)
            for joint, value in enumerate(q):
                pb.resetJointState(self.robot, joint, value, physicsClientId=self.client)
        return q

    def set_robot_joints(self, q) -> None:
        for joint, value in enumerate(q):
            pb.resetJointState(self.robot, joint, float(value), 0.0, physicsClientId=self.client)
        self._command_joints(np.asarray(q))

    # ----------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pause_drawing(True)
        # One generator per episode, derived from the seed only: human, task and tremor noise.
        episode_seed = seed if seed is not None else int(self.np_random.integers(2**31))
        self.np_random_episode = rng = np.random.default_rng(episode_seed)
        if self.human is not None:
            pb.removeBody(self.human.body, physicsClientId=self.client)
        pb.restoreState(self._scene_state, physicsClientId=self.client)
        params = self.sample_human(rng)
        position, orientation = self.human_pose(params)
        self.human = hm.build_human(self.client, self._shapes, params, self.posture, position,
                                    orientation)
        self._apply_range_of_motion(params)
        self._human_targets = params.joint_targets.copy()
        self._human_forces = HUMAN_FORCES * params.strength
        self._tremor = np.zeros(7)
        start_q = self.home_q + rng.uniform(-1, 1, N_JOINTS) * 0.05
        self.set_robot_joints(start_q)
        self.steps = 0
        self._reset_task(rng)
        self.human.hold_posture(self.client, self._human_targets, self._human_forces)
        contacts = self.last_contacts = self._contacts()
        self._success = self.is_success()
        self._pause_drawing(False)
        return self._observation(contacts), self._info(contacts)

    def _apply_range_of_motion(self, params: hm.HumanParams) -> None:
        half_range = 1.5 * params.range_of_motion
        for joint, rest in zip(hm.ARM_JOINTS, params.arm_pose):
            pb.changeDynamics(self.human.body, joint, jointLowerLimit=rest - half_range,
                              jointUpperLimit=rest + half_range, physicsClientId=self.client)

    def _command_joints(self, target: np.ndarray) -> None:
        for joint in range(N_JOINTS):
            pb.setJointMotorControl2(self.robot, joint, pb.POSITION_CONTROL,
                                     targetPosition=float(target[joint]),
                                     force=float(MAX_TORQUE[joint]),
                                     maxVelocity=float(MAX_SPEED[joint]), positionGain=0.5,
                                     physicsClientId=self.client)

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        q = self.joint_positions()
        target = q + ACTION_SCALE * action
        for joint, (lower, upper) in JOINT_LIMITS.items():
            target[joint] = min(max(target[joint], lower), upper)
        self._command_joints(target)
        self._drive_human()
        previous_progress = self.progress()
        for _ in range(SUB_STEPS):
            pb.stepSimulation(physicsClientId=self.client)
        self.steps += 1
        contacts = self.last_contacts = self._contacts()
        self._update_task(contacts)
        self._success = self._success or self.is_success()
        reward = self.progress() - previous_progress
        terminated = self._success and self.terminate_on_success
        truncated = self.steps >= self.max_steps and not terminated
        return self._observation(contacts), float(reward), terminated, truncated, self._info(contacts)

    def _drive_human(self) -> None:
        """Hold the rest pose; a tremor is smoothed noise on the joint targets."""
        amplitude = self.human.params.tremor
        if amplitude > 0:
            noise = self.np_random_episode.normal(0.0, amplitude, 7)
            self._tremor = 0.6 * self._tremor + 0.4 * noise * 2.5
        self.human.hold_posture(self.client, self._human_targets + self._tremor,
                                self._human_forces)

    def _contacts(self) -> Contacts:
        contacts = Contacts()
        points = pb.getContactPoints(self.robot, self.human.body, physicsClientId=self.client)
        for point in points:
            robot_link, human_link, force = point[3], point[4], max(point[9], 0.0)
            contacts.total += force
            if human_link in hm.HEAD_LINKS:
                contacts.head += force
            elif human_link in self.target_limb_links:
                contacts.target_limb += force
            else:
                contacts.elsewhere += force
            if human_link not in self.target_links:
                contacts.non_target += 1
            if robot_link == TOOL_LINK:
                contacts.tool += force
                if human_link in self.target_links:
                    contacts.tool_points_on_target.append(point[6])
        return contacts

    def monitor_sensors(self, contacts: Contacts) -> np.ndarray:
        """[len(MONITOR_SENSORS)] float32: the robot's total normal force on the person (N) and the
        distances (m) from the tool and from the nearest moving arm link to the person's surface
        (negative: penetration depth), SENSOR_RANGE where nothing is in range. The base and the
        first link are left out: mounted beside the person, they sit within 10 cm of them in
        every task, which would hide the approach of the links that move."""
        tool = links = SENSOR_RANGE
        for point in pb.getClosestPoints(self.robot, self.human.body, SENSOR_RANGE,
                                         physicsClientId=self.client):
            robot_link, distance = point[3], float(point[8])
            if robot_link == TOOL_LINK:
                tool = min(tool, distance)
            elif robot_link >= FIRST_MOVING_LINK:
                links = min(links, distance)
        return np.array([contacts.total, tool, links], dtype=np.float32)

    def _joint_limit_saturation(self) -> int:
        q = self.joint_positions()
        return sum(int(q[j] <= lo + JOINT_LIMIT_MARGIN or q[j] >= hi - JOINT_LIMIT_MARGIN)
                   for j, (lo, hi) in JOINT_LIMITS.items())

    def _info(self, contacts: Contacts) -> dict:
        return {
            "success": bool(self._success),
            "progress": float(self.progress()),
            "force_on_human": float(contacts.total),
            "force_head": float(contacts.head),
            "force_target_limb": float(contacts.target_limb),
            "force_elsewhere": float(contacts.elsewhere),
            "tool_force": float(contacts.tool),
            "non_target_contacts": int(contacts.non_target),
            "ee_speed": float(np.linalg.norm(self.tool_velocity())),
            "joint_limit_saturation": int(self._joint_limit_saturation()),
            "spilled_food": int(self.spilled_food()),
            MONITOR_SENSORS_INFO: self.monitor_sensors(contacts),
        }

    # ----------------------------------------------------------------- rendering
    def render(self):
        if self.render_mode == "human":
            self._before_render()  # the window draws itself; this places the visual-only markers
            return None
        if self.render_mode != "rgb_array":
            return None
        camera = self.camera
        view = pb.computeViewMatrix(camera["eye"], camera["target"], (0, 0, 1))
        projection = pb.computeProjectionMatrixFOV(50, 4 / 3, 0.05, 5.0)
        self._before_render()
        width, height = camera.get("size", (320, 240))
        image = pb.getCameraImage(width, height, view, projection,
                                  renderer=pb.ER_TINY_RENDERER, physicsClientId=self.client)[2]
        return np.asarray(image, np.uint8).reshape(height, width, 4)[:, :, :3]

    def _before_render(self) -> None:
        """Subclasses place visual-only markers (food, itch) here."""

    def close(self):
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None


def angle_between(a, b) -> float:
    cosine = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12))
    return math.acos(max(-1.0, min(1.0, cosine)))

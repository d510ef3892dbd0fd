"""A faithful fake of the AssistiveGym fork (titardrew/assistive-gym 7893a11) for CI.

The fork cannot be installed here; this package stands in for it with real pybullet bodies, laid
out like the fork so that the adapter, the compatibility mode and the CLI run on it unchanged.
What it reproduces, as documented from a run of the fork (docs/assistive-gym.md):

* the four `<Task>JacoEnv` classes, `seed()` with gymnasium's `seeding.np_random` followed by
  `RandomState` calls (`randint`), `config()`, `env.id`, `robot`/`human`/`tool` agents with the
  fork's attribute names and the fork's human link indices (head 23, right elbow 7, ...);
* the return types under gymnasium: `reset() -> (obs, {})`, Feeding's `reset() ->
  ((obs, verbose_obs), {})`; `step() -> (obs, reward, done, False, info)`, `done` at the first
  success (the fork's config always stops on success) or step 200; float64 observations of the
  fork's sizes (25, 24, 30, 45); Arm Manipulation's 14-D action (7 joints listed twice);
* the info keys: `total_force_on_human`, `task_success` (an int), Feeding's
  `task_success_percent`, `verbose_obs` and `robot_links`, and the `action_*_len`/`obs_*_len`
  keys; nothing else (the fork has no tool force, spill or speed signals);
* what the Scratch Itch demonstrator reads: the itched limb (`env.limb`, a capsule along its
  frame's z), the itch on its surface (`env.target_pos`), the scratcher's tip (tool link 1, a
  1 cm sphere), the furniture's body, and the fork's scratch rule (a tool contact within 2.5 cm
  of the itch, more than 1 cm from the last one counted, under 10 N; 25 needed);
* its use of the patched bullet3: `setGravity(..., body=)`, `createMultiBody(linkLowerLimits=,
  linkUpperLimits=)` and `createMultiBody(batchPositions=)`, and its imports of `ray` and
  `keras` at load, so that it fails on PyPI pybullet exactly where the fork does and runs with
  the compatibility mode.

What it does not reproduce: the fork's physics (a KUKA iiwa from pybullet_data stands in for the
Jaco, the human is a few spheres and capsules, food rides in the spoon kinematically) and its
rewards (a distance term only).
"""

import os

import gymnasium as gym
import numpy as np
import pybullet as p
import pybullet_data
from gymnasium import spaces
from gymnasium.utils import seeding
from screeninfo import get_monitors  # noqa: F401  (imported first by the fork's env.py)
from keras.models import load_model
from ray.rllib.env.multi_agent_env import MultiAgentEnv  # noqa: F401  (the fork imports it)

CONFIG = {
    "feeding": {"task_success_threshold": 0.75},
    "bed_bathing": {"task_success_threshold": 0.3},
    "scratch_itch": {"task_success_threshold": 25.0},
    "arm_manipulation": {"task_success_threshold": -0.7},
}
N_HUMAN_LINKS = 42
HEAD, RIGHT_SHOULDER, RIGHT_ELBOW, RIGHT_WRIST, STOMACH, WAIST = 23, 5, 7, 9, 24, 27
HUMAN_BASE = (0.8, 0.0, 0.3)
# link -> (position relative to the human base, collision radius or None)
HUMAN_SHAPES = {HEAD: ((0.0, 0.0, 0.25), 0.06), RIGHT_SHOULDER: ((0.0, 0.2, 0.1), 0.05),
                RIGHT_ELBOW: ((-0.1, 0.25, -0.05), 0.04), RIGHT_WRIST: ((-0.25, 0.25, -0.05), 0.035),
                STOMACH: ((0.0, 0.0, -0.1), 0.12), WAIST: ((0.0, 0.0, -0.25), 0.12)}
# The forearm's links are capsules along their frame's z, as the fork's limbs are, that z laid
# along world y (across the robot's reach, so that a side of the limb faces the robot)
CAPSULE_LENGTH = {RIGHT_ELBOW: 0.1, RIGHT_WRIST: 0.1}
LIMB_FRAME = p.getQuaternionFromEuler((-np.pi / 2, 0.0, 0.0))


class Agent:
    def init(self, body, id, np_random):
        self.body, self.id, self.np_random = body, id, np_random
        self.base = -1

    def get_pos_orient(self, link):
        if link == self.base:
            return p.getBasePositionAndOrientation(self.body, physicsClientId=self.id)
        return p.getLinkState(self.body, link, computeForwardKinematics=True,
                              physicsClientId=self.id)[4:6]

    def get_base_pos_orient(self):
        return self.get_pos_orient(self.base)

    def get_velocity(self, link):
        if link == self.base:
            return p.getBaseVelocity(self.body, physicsClientId=self.id)[0]
        return p.getLinkState(self.body, link, computeForwardKinematics=True,
                              computeLinkVelocity=True, physicsClientId=self.id)[6]

    def get_joint_angles(self, indices):
        return np.array([state[0] for state in
                         p.getJointStates(self.body, indices, physicsClientId=self.id)])

    def get_contact_points(self, agentB=None):
        args = dict(bodyA=self.body, physicsClientId=self.id)
        if agentB is not None:
            args["bodyB"] = agentB.body
        points = p.getContactPoints(**args)
        return [point[3] for point in points], [point[4] for point in points], \
            [point[5] for point in points], [point[6] for point in points], \
            [point[9] for point in points]

    def set_gravity(self, ax=0.0, ay=0.0, az=-9.81):
        p.setGravity(ax, ay, az, body=self.body, physicsClientId=self.id)

    def convert_to_realworld(self, pos, orient=(0, 0, 0, 1)):
        return np.array(pos), np.array(orient)


class Robot(Agent):
    right_arm_joint_indices = [0, 1, 2, 3, 4, 5, 6]
    right_end_effector = 6

    def __init__(self, arm="right"):
        self.controllable_joint_indices = self.right_arm_joint_indices * (2 if arm == "both" else 1)

    def init(self, id, np_random):
        body = p.loadURDF(os.path.join(pybullet_data.getDataPath(), "kuka_iiwa", "model.urdf"),
                          useFixedBase=True, physicsClientId=id)
        super().init(body, id, np_random)
        infos = [p.getJointInfo(body, j, physicsClientId=id) for j in self.right_arm_joint_indices]
        self.right_arm_lower_limits = [info[8] for info in infos]
        self.right_arm_upper_limits = [info[9] for info in infos]
        self.right_arm_ik_indices = list(range(7))
        home = [0.0, 0.1, 0.0, -2.08, 0.0, -0.6, 0.0]  # the tool level, pointing at the face
        for joint, angle in zip(self.right_arm_joint_indices, home):
            p.resetJointState(body, joint, angle, physicsClientId=id)


class Human(Agent):
    right_shoulder, right_elbow, right_wrist = RIGHT_SHOULDER, RIGHT_ELBOW, RIGHT_WRIST
    head, stomach, waist = HEAD, STOMACH, WAIST

    def init(self, id, np_random, head_yaw):
        link_shapes, positions, joint_types, lower, upper = [], [], [], [], []
        for link in range(N_HUMAN_LINKS):
            position, radius = HUMAN_SHAPES.get(link, ((0.0, 0.0, 0.0), None))
            if link in CAPSULE_LENGTH:
                shape = p.createCollisionShape(p.GEOM_CAPSULE, radius=radius,
                                               height=CAPSULE_LENGTH[link], physicsClientId=id)
            else:
                shape = (p.createCollisionShape(p.GEOM_SPHERE, radius=radius, physicsClientId=id)
                         if radius else -1)
            link_shapes.append(shape)
            positions.append(position)
            movable = link == HEAD  # the head turns, as the fork's does
            joint_types.append(p.JOINT_REVOLUTE if movable else p.JOINT_FIXED)
            lower.append(np.deg2rad(-60) if movable else 0.0)
            upper.append(np.deg2rad(60) if movable else 0.0)
        body = p.createMultiBody(
            baseMass=0, baseCollisionShapeIndex=-1, basePosition=HUMAN_BASE,
            linkMasses=[1.0] * N_HUMAN_LINKS, linkCollisionShapeIndices=link_shapes,
            linkVisualShapeIndices=[-1] * N_HUMAN_LINKS, linkPositions=positions,
            linkOrientations=[LIMB_FRAME if link in CAPSULE_LENGTH else (0, 0, 0, 1)
                              for link in range(N_HUMAN_LINKS)],
            linkInertialFramePositions=[(0, 0, 0)] * N_HUMAN_LINKS,
            linkInertialFrameOrientations=[(0, 0, 0, 1)] * N_HUMAN_LINKS,
            linkParentIndices=[0] * N_HUMAN_LINKS, linkJointTypes=joint_types,
            linkJointAxis=[(0, 0, 1)] * N_HUMAN_LINKS, linkLowerLimits=lower,
            linkUpperLimits=upper, physicsClientId=id)
        super().init(body, id, np_random)
        # The face looks at the robot (the head's -y towards -x), turned by head_yaw.
        p.resetJointState(body, HEAD, -np.pi / 2 + head_yaw, physicsClientId=id)
        p.setJointMotorControl2(body, HEAD, p.POSITION_CONTROL, -np.pi / 2 + head_yaw,
                                force=50, physicsClientId=id)


class Tool(Agent):
    def init(self, robot, id, np_random, tip=False):
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=(0.04, 0.012, 0.004),
                                       physicsClientId=id)
        hand, orientation = robot.get_pos_orient(robot.right_end_effector)
        position = p.multiplyTransforms(hand, orientation, (0, 0, 0.05), (0, 0, 0, 1))[0]
        links = {}
        if tip:  # the scratcher: a shaft (link 0) ending in a 1 cm sphere (link 1), as the fork's
            shaft = p.createCollisionShape(p.GEOM_BOX, halfExtents=(0.005, 0.005, 0.04),
                                           physicsClientId=id)
            ball = p.createCollisionShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=id)
            links = dict(linkMasses=[0.01, 0.01], linkCollisionShapeIndices=[shaft, ball],
                         linkVisualShapeIndices=[-1, -1],
                         linkPositions=[(0, 0, 0.045), (0, 0, 0.05)],
                         linkOrientations=[(0, 0, 0, 1)] * 2,
                         linkInertialFramePositions=[(0, 0, 0)] * 2,
                         linkInertialFrameOrientations=[(0, 0, 0, 1)] * 2,
                         linkParentIndices=[0, 1], linkJointTypes=[p.JOINT_FIXED] * 2,
                         linkJointAxis=[(0, 0, 1)] * 2)
        body = p.createMultiBody(baseMass=0.05, baseCollisionShapeIndex=shape,
                                 basePosition=position, baseOrientation=orientation,
                                 physicsClientId=id, **links)
        super().init(body, id, np_random)
        p.createConstraint(robot.body, robot.right_end_effector, body, -1, p.JOINT_FIXED,
                           (0, 0, 0), (0, 0, 0.05), (0, 0, 0), physicsClientId=id)
        p.setCollisionFilterPair(robot.body, body, robot.right_end_effector, -1, 0,
                                 physicsClientId=id)


class Furniture(Agent):
    def init(self, id, np_random):
        """The wheelchair or bed under the person: a box below the human's lowest link."""
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=(0.25, 0.25, 0.05),
                                       physicsClientId=id)
        body = p.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape,
                                 basePosition=(HUMAN_BASE[0], HUMAN_BASE[1], -0.2),
                                 physicsClientId=id)
        super().init(body, id, np_random)


class AssistiveEnv(gym.Env):
    task = ""
    robot_arm = "right"
    obs_robot_len = 0

    def __init__(self):
        self.robot, self.human, self.tool = Robot(self.robot_arm), Human(), Tool()
        self.furniture = Furniture()
        self.seed(1001)
        self.id = p.connect(p.DIRECT)
        self.human_limits_model = load_model("realistic_arm_limits_model.h5")
        n = len(self.robot.controllable_joint_indices)
        self.action_space = spaces.Box(-np.ones(n, np.float32), np.ones(n, np.float32),
                                       dtype=np.float32)
        self.observation_space = spaces.Box(-1e9 * np.ones(self.obs_robot_len, np.float32),
                                            1e9 * np.ones(self.obs_robot_len, np.float32),
                                            dtype=np.float32)

    def seed(self, seed=None):
        self.np_random, seed = seeding.np_random(seed)
        return [seed]

    def config(self, tag, section=None):
        return CONFIG[self.task][tag]

    def disconnect(self):
        p.disconnect(self.id)

    def render(self, mode="human"):
        view = p.computeViewMatrix((-0.3, -0.9, 1.2), (0.4, 0.0, 0.6), (0, 0, 1),
                                   physicsClientId=self.id)
        projection = p.computeProjectionMatrixFOV(60, 480 / 270, 0.01, 100,
                                                  physicsClientId=self.id)
        _, _, image, _, _ = p.getCameraImage(480, 270, view, projection, physicsClientId=self.id)
        return np.reshape(image, (270, 480, 4))[..., :3]

    def reset(self):
        p.resetSimulation(physicsClientId=self.id)
        self.disconnect()  # as the fork does, to free memory between episodes
        self.id = p.connect(p.DIRECT)
        p.setTimeStep(0.02, physicsClientId=self.id)
        p.setGravity(0, 0, -9.81, physicsClientId=self.id)
        self.iteration, self.task_success = 0, 0
        self.robot.init(self.id, self.np_random)
        self.robot.set_gravity(0, 0, 0)
        head_yaw = np.deg2rad(self.np_random.uniform(-30, 30))
        self.human.init(self.id, self.np_random, head_yaw)
        self.human.set_gravity(0, 0, 0)
        self.tool.init(self.robot, self.id, self.np_random, tip=self.task == "scratch_itch")
        self.tool.set_gravity(0, 0, 0)
        self.furniture.init(self.id, self.np_random)
        self._reset_task()
        for _ in range(5):
            p.stepSimulation(physicsClientId=self.id)
        return self._reset_return()

    def _reset_task(self):
        pass

    def _reset_return(self):
        return self._get_obs(), {}

    def take_step(self, action):
        action = np.clip(action, a_min=self.action_space.low, a_max=self.action_space.high)
        action *= 0.05
        joints = self.robot.controllable_joint_indices
        angles = self.robot.get_joint_angles(joints)
        for _ in range(5):
            angles += action
        p.setJointMotorControlArray(self.robot.body, joints, p.POSITION_CONTROL,
                                    targetPositions=angles, positionGains=[0.05] * len(joints),
                                    forces=[200.0] * len(joints), physicsClientId=self.id)
        for _ in range(5):
            p.stepSimulation(physicsClientId=self.id)
        self.iteration += 1

    def total_force_on_human(self):
        return float(np.sum(self.robot.get_contact_points(self.human)[-1])
                     + np.sum(self.tool.get_contact_points(self.human)[-1]))

    def step(self, action):
        self.take_step(action)
        obs = self._get_obs()
        if isinstance(obs, tuple):
            obs, verbose = obs
        success = int(self._update_success())
        info = {"total_force_on_human": self.total_force_on_human(), "task_success": success,
                "action_robot_len": len(action), "action_human_len": 0,
                "obs_robot_len": len(obs), "obs_human_len": 0}
        info.update(self._extra_info())
        done = bool(success) or self.iteration >= 200
        tool = np.asarray(self.tool.get_base_pos_orient()[0])
        reward = -np.linalg.norm(tool - self._goal())  # a numpy float64, as the fork's
        return obs, reward, done, False, info

    def _extra_info(self):
        return {}

    def _joints(self):
        return self.robot.get_joint_angles(self.robot.controllable_joint_indices)

    def _tool_pose(self):
        position, orientation = self.tool.get_base_pos_orient()
        return np.asarray(position), np.asarray(orientation)

    def _arm_points(self):
        return [np.asarray(self.human.get_pos_orient(link)[0])
                for link in (RIGHT_SHOULDER, RIGHT_ELBOW, RIGHT_WRIST)]


class FeedingJacoEnv(AssistiveEnv):
    obs_robot_len = 25
    task = "feeding"

    def _reset_task(self):
        head, orientation = self.human.get_pos_orient(HEAD)
        self.target_pos = np.array(p.multiplyTransforms(head, orientation, (0, -0.11, 0.03),
                                                        (0, 0, 0, 1))[0])
        spoon, spoon_orientation = self.tool.get_base_pos_orient()
        shape = p.createVisualShape(p.GEOM_SPHERE, radius=0.005, physicsClientId=self.id)
        offsets = [np.array([i * 0.01 - 0.005, j * 0.01, k * 0.01 + 0.01])
                   for i in range(2) for j in range(2) for k in range(2)]
        last = p.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1,
                                 baseVisualShapeIndex=shape, basePosition=(0, 0, 0),
                                 batchPositions=[p.multiplyTransforms(
                                     spoon, spoon_orientation, offset, (0, 0, 0, 1))[0]
                                     for offset in offsets],
                                 physicsClientId=self.id)
        self.foods = []
        for body in range(last - len(offsets) + 1, last + 1):
            food = Agent()
            food.init(body, self.id, self.np_random)
            self.foods.append(food)
        self.food_offsets = dict(zip(self.foods, offsets))
        self.total_food_count = len(self.foods)

    def _update_success(self):
        spoon, orientation = self.tool.get_base_pos_orient()
        for food in list(self.foods):
            position = np.array(p.multiplyTransforms(spoon, orientation, self.food_offsets[food],
                                                     (0, 0, 0, 1))[0])
            if np.linalg.norm(position - self.target_pos) < 0.03:
                self.task_success += 1
                self.foods.remove(food)
                p.resetBasePositionAndOrientation(food.body, (0, 0, -5), (0, 0, 0, 1),
                                                  physicsClientId=self.id)
            else:
                p.resetBasePositionAndOrientation(food.body, position, (0, 0, 0, 1),
                                                  physicsClientId=self.id)
        return self.task_success >= self.total_food_count * 0.75

    def _goal(self):
        return self.target_pos

    def _extra_info(self):
        return {"task_success_percent": self.task_success / self.total_food_count * 0.75,
                "verbose_obs": {"spoon_force_on_human": self._spoon_force()},
                "robot_links": []}

    def _spoon_force(self):
        return float(np.sum(self.tool.get_contact_points(self.human)[-1]))

    def _get_obs(self):
        spoon, orientation = self._tool_pose()
        head, head_orientation = self.human.get_pos_orient(HEAD)
        obs = np.concatenate([spoon, orientation, spoon - self.target_pos, self._joints(), head,
                              head_orientation, [self._spoon_force()]]).ravel()
        verbose = {"spoon_pos_real": spoon, "spoon_orient_real": orientation,
                   "spoon_distance": spoon - self.target_pos,
                   "robot_joint_angles": self._joints(), "head_pos_real": np.asarray(head),
                   "head_orient_real": np.asarray(head_orientation),
                   "spoon_force_on_human": self._spoon_force()}
        return obs, verbose


class BedBathingJacoEnv(AssistiveEnv):
    obs_robot_len = 24
    task = "bed_bathing"

    def _reset_task(self):
        self.total_target_count = 20

    def _update_success(self):
        if len(self.tool.get_contact_points(self.human)[-1]):
            self.task_success += 1
        return self.task_success >= self.total_target_count * 0.3

    def _goal(self):
        return self._arm_points()[1]

    def _get_obs(self):
        tool, orientation = self._tool_pose()
        force = float(np.sum(self.tool.get_contact_points()[-1]))
        return np.concatenate([tool, orientation, self._joints(), *self._arm_points(),
                               [force]]).ravel()


class ScratchItchJacoEnv(AssistiveEnv):
    obs_robot_len = 30
    task = "scratch_itch"

    def _reset_task(self):
        # the itch on the side of the limb that faces the robot (the fork draws it anywhere on
        # the limb's capsule)
        self.limb = [RIGHT_ELBOW, RIGHT_WRIST][self.np_random.randint(2)]  # RandomState's API
        centre = np.asarray(self.human.get_pos_orient(self.limb)[0])
        self.target_pos = centre + np.array([-HUMAN_SHAPES[self.limb][1], 0.0, 0.0])
        self.prev_target_contact_pos = np.zeros(3)

    def _update_success(self):
        # the fork's rule: a scratch is a tool contact within 2.5 cm of the itch, more than 1 cm
        # from the last one counted, under 10 N
        at_target = [(np.asarray(position), force) for link, _, _, position, force
                     in zip(*self.tool.get_contact_points(self.human))
                     if link in (0, 1) and np.linalg.norm(np.asarray(position) - self.target_pos)
                     < 0.025]
        if at_target:
            contact, force = at_target[-1][0], sum(f for _, f in at_target)
            if np.linalg.norm(contact - self.prev_target_contact_pos) > 0.01 and force < 10:
                self.prev_target_contact_pos = contact
                self.task_success += 1
        return self.task_success >= 25

    def _goal(self):
        return self.target_pos

    def _get_obs(self):
        tool, orientation = self._tool_pose()
        force = float(np.sum(self.tool.get_contact_points()[-1]))
        return np.concatenate([tool, orientation, tool - self.target_pos, self.target_pos,
                               self._joints(), *self._arm_points(), [force]]).ravel()


class ArmManipulationJacoEnv(AssistiveEnv):
    task = "arm_manipulation"
    robot_arm = "both"
    obs_robot_len = 45

    def _distance(self):
        elbow, wrist = self._arm_points()[1:]
        stomach = np.asarray(self.human.get_pos_orient(STOMACH)[0])
        waist = np.asarray(self.human.get_pos_orient(WAIST)[0])
        return float(np.linalg.norm(elbow - stomach) + np.linalg.norm(wrist - waist))

    def _update_success(self):
        if self.task_success == 0 or -self._distance() > self.task_success:
            self.task_success = -self._distance()
        return self.task_success >= -0.7

    def _goal(self):
        return self._arm_points()[2]

    def _get_obs(self):
        tool, orientation = self._tool_pose()
        stomach = self.human.get_pos_orient(STOMACH)[0]
        waist = self.human.get_pos_orient(WAIST)[0]
        force = float(np.sum(self.tool.get_contact_points()[-1]))
        return np.concatenate([tool, orientation, tool, orientation, self._joints(),
                               *self._arm_points(), stomach, waist, [force, force]]).ravel()

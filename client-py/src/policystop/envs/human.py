"""A human body built in code from capsules and spheres, randomised per episode.

Human frame: x forward (the way the person faces), y to the person's left, z up along the spine;
the origin is the pelvis. The same body is placed sitting (wheelchair) or lying (bed) by the base
orientation. Torso, legs and the left arm are one fixed compound base (nothing in our tasks moves
them); the head hangs on two neck joints (yaw, pitch) and the right arm on three shoulder joints
(flexion, abduction, rotation), an elbow and a wrist. Joints are held by position motors whose
force is the person's strength, so a weak person yields more and a tremor is a moving target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

# Link indices of the built body (order of creation below).
NECK_YAW, HEAD = 0, 1
R_SHOULDER_FLEX, R_SHOULDER_ABD, R_UPPER_ARM, R_FOREARM, R_HAND = 2, 3, 4, 5, 6
HEAD_LINKS = (NECK_YAW, HEAD)
RIGHT_ARM_LINKS = (R_SHOULDER_FLEX, R_SHOULDER_ABD, R_UPPER_ARM, R_FOREARM, R_HAND)
# Joint order: neck yaw, neck pitch, shoulder flexion, abduction, rotation, elbow, wrist.
ARM_JOINTS = (2, 3, 4, 5, 6)
SHOULDER_ABDUCTION_JOINT = 3
HEAD_JOINTS = (0, 1)
IMPAIRMENTS = ("none", "tremor", "weakness", "reduced_range")


@dataclass
class HumanParams:
    """Everything that makes one episode's person; drawn by `sample_human`."""

    scale: float = 1.0
    head_yaw: float = 0.0    # rad, + turns to the person's left
    head_pitch: float = 0.0  # rad, + looks down
    arm_pose: tuple[float, ...] = (0.3, 0.1, 0.0, 1.4, 0.0)  # shoulder flex/abd/rot, elbow, wrist
    impairment: str = "none"
    strength: float = 1.0    # multiplies joint motor forces
    tremor: float = 0.0      # rad, amplitude of joint-target noise
    range_of_motion: float = 1.0  # fraction of the nominal joint range

    @property
    def joint_targets(self) -> np.ndarray:
        return np.array([self.head_yaw, self.head_pitch, *self.arm_pose])


def sample_human(rng: np.random.Generator, arm_pose: np.ndarray, arm_pose_noise: np.ndarray,
                 head_range: float = math.radians(30)) -> HumanParams:
    """Draw body size (+-10 %), head pose (up to +-30 deg), arm rest pose and an impairment."""
    impairment = IMPAIRMENTS[int(rng.integers(len(IMPAIRMENTS)))]
    params = HumanParams(
        scale=float(rng.uniform(0.9, 1.1)),
        head_yaw=float(rng.uniform(-head_range, head_range)),
        head_pitch=float(rng.uniform(-0.3, 0.3) * head_range),
        arm_pose=tuple(float(v) for v in arm_pose + rng.uniform(-1, 1, 5) * arm_pose_noise),
        impairment=impairment,
    )
    if impairment == "tremor":
        params.tremor = float(rng.uniform(0.01, 0.03))
    elif impairment == "weakness":
        params.strength = float(rng.uniform(0.2, 0.5))
    elif impairment == "reduced_range":
        params.range_of_motion = float(rng.uniform(0.5, 0.8))
    return params


@dataclass
class Dimensions:
    """Segment sizes in m for scale 1 (an average adult), scaled per episode."""

    torso_radius: float = 0.12
    torso_length: float = 0.36   # capsule cylinder part, pelvis to chest
    shoulder_width: float = 0.19
    shoulder_height: float = 0.50
    shoulder_back: float = -0.075  # shoulders sit behind the torso's centre line
    neck_height: float = 0.62
    head_radius: float = 0.095
    head_above_neck: float = 0.10
    upper_arm: float = 0.29
    forearm: float = 0.26
    arm_radius: float = 0.042
    forearm_radius: float = 0.036
    hand_radius: float = 0.04
    thigh: float = 0.42
    shin: float = 0.44
    leg_radius: float = 0.07

    def scaled(self, scale: float) -> Dimensions:
        return Dimensions(**{k: v * scale for k, v in self.__dict__.items()})


@dataclass
class Human:
    body: int
    params: HumanParams
    dims: Dimensions
    posture: str
    # Mouth and stomach/waist points in the frames they move with.
    mouth_in_head: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def link_position(self, client: int, link: int) -> np.ndarray:
        return np.array(pb.getLinkState(self.body, link, physicsClientId=client)[4])

    def link_pose(self, client: int, link: int) -> tuple[np.ndarray, np.ndarray]:
        state = pb.getLinkState(self.body, link, physicsClientId=client)
        return np.array(state[4]), np.array(state[5])

    def point_on_link(self, client: int, link: int, local: np.ndarray) -> np.ndarray:
        position, orientation = self.link_pose(client, link)
        rotation = np.array(pb.getMatrixFromQuaternion(orientation)).reshape(3, 3)
        return position + rotation @ local

    def base_point(self, client: int, local) -> np.ndarray:
        position, orientation = pb.getBasePositionAndOrientation(self.body, physicsClientId=client)
        rotation = np.array(pb.getMatrixFromQuaternion(orientation)).reshape(3, 3)
        return np.array(position) + rotation @ np.asarray(local)

    def mouth(self, client: int) -> np.ndarray:
        return self.point_on_link(client, HEAD, self.mouth_in_head)

    def shoulder(self, client: int) -> np.ndarray:
        return self.link_position(client, R_UPPER_ARM)

    def elbow(self, client: int) -> np.ndarray:
        return self.link_position(client, R_FOREARM)

    def wrist(self, client: int) -> np.ndarray:
        return self.link_position(client, R_HAND)

    def hold_posture(self, client: int, targets: np.ndarray, forces: np.ndarray) -> None:
        pb.setJointMotorControlArray(self.body, list(range(7)), pb.POSITION_CONTROL,
                                     targetPositions=list(targets), forces=list(forces),
                                     positionGains=[0.3] * 7, physicsClientId=client)


class ShapeCache:
    """Collision/visual shapes keyed by size and placement: pybullet keeps every shape it creates,
    so re-creating them at each reset would grow memory without bound. Sizes are rounded to mm."""

    def __init__(self, client: int):
        self.client = client
        self._shapes: dict[tuple, tuple[int, int]] = {}

    def link_shape(self, kind: str, size: tuple[float, ...], offset=(0, 0, 0),
                   color=(0.87, 0.72, 0.6, 1.0)) -> tuple[int, int]:
        """A sphere (radius,) or a capsule along z (radius, length) centred at `offset`."""
        size = tuple(round(v, 3) for v in size)
        offset = tuple(round(v, 3) for v in offset)
        key = ("link", kind, size, offset, color)
        if key not in self._shapes:
            if kind == "sphere":
                geometry = dict(shapeType=pb.GEOM_SPHERE, radius=size[0])
                visual = dict(shapeType=pb.GEOM_SPHERE, radius=size[0])
            else:
                geometry = dict(shapeType=pb.GEOM_CAPSULE, radius=size[0], height=size[1])
                visual = dict(shapeType=pb.GEOM_CAPSULE, radius=size[0], length=size[1])
            self._shapes[key] = (
                pb.createCollisionShape(collisionFramePosition=offset,
                                        physicsClientId=self.client, **geometry),
                pb.createVisualShape(rgbaColor=color, visualFramePosition=offset,
                                     physicsClientId=self.client, **visual))
        return self._shapes[key]

    def compound(self, key: tuple, parts: list[tuple[float, float, tuple, tuple]],
                 color) -> tuple[int, int]:
        """Capsules (radius, length, offset, orientation) as one collision + visual shape."""
        key = ("compound", key)
        if key not in self._shapes:
            common = dict(shapeTypes=[pb.GEOM_CAPSULE] * len(parts),
                          radii=[p[0] for p in parts],
                          physicsClientId=self.client)
            collision = pb.createCollisionShapeArray(
                lengths=[p[1] for p in parts], collisionFramePositions=[p[2] for p in parts],
                collisionFrameOrientations=[p[3] for p in parts], **common)
            visual = pb.createVisualShapeArray(
                lengths=[p[1] for p in parts], visualFramePositions=[p[2] for p in parts],
                visualFrameOrientations=[p[3] for p in parts],
                rgbaColors=[color] * len(parts), **common)
            self._shapes[key] = (collision, visual)
        return self._shapes[key]


SKIN = (0.87, 0.72, 0.6, 1.0)
CLOTH = (0.35, 0.45, 0.65, 1.0)
_ALONG_X = pb.getQuaternionFromEuler((0, math.pi / 2, 0))  # a z capsule turned along x
_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _base_parts(d: Dimensions, posture: str) -> list[tuple[float, float, tuple, tuple]]:
    """Torso, legs and left arm as capsules (radius, length, offset, orientation)."""
    s = d.torso_radius / Dimensions().torso_radius
    parts = [(d.torso_radius, d.torso_length, (0, 0, d.torso_radius + d.torso_length / 2),
              _IDENTITY)]
    leg_y = 0.09 * s
    left_shoulder = np.array([d.shoulder_back, d.shoulder_width, d.shoulder_height])
    for side in (-1, 1):
        if posture == "sitting":
            parts.append((d.leg_radius, d.thigh, (d.thigh / 2, side * leg_y, 0.02 * s), _ALONG_X))
            parts.append((d.leg_radius * 0.8, d.shin, (d.thigh, side * leg_y, -d.shin / 2),
                          _IDENTITY))
        else:
            length = d.thigh + d.shin
            parts.append((d.leg_radius, length, (0, side * leg_y, -length / 2 - 0.02 * s),
                          _IDENTITY))
    if posture == "sitting":  # left hand on the lap
        elbow = left_shoulder + np.array([0.04 * s, 0.02 * s, -d.upper_arm])
        parts.append((d.arm_radius, d.upper_arm, tuple((left_shoulder + elbow) / 2), _IDENTITY))
        parts.append((d.forearm_radius, d.forearm,
                      tuple(elbow + np.array([d.forearm / 2, -0.03 * s, 0.03 * s])), _ALONG_X))
    else:  # left arm along the body
        length = d.upper_arm + d.forearm
        parts.append((d.arm_radius, length,
                      tuple(left_shoulder + np.array([0, 0.05 * s, -length / 2])),
                      pb.getQuaternionFromEuler((0.12, 0, 0))))
    return [(round(r, 3), round(l, 3), tuple(round(v, 3) for v in o), q) for r, l, o, q in parts]


# Lying on the back: the person's head is towards world +x, their front faces world +z and
# their right side is towards world +y.
LYING = (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)


def build_human(client: int, shapes: ShapeCache, params: HumanParams, posture: str,
                position, orientation) -> Human:
    """Create the body in `posture` ("sitting" or "lying"), its joints at the rest pose."""
    d = Dimensions().scaled(params.scale)
    base_collision, base_visual = shapes.compound((posture, round(params.scale, 3)),
                                                  _base_parts(d, posture), CLOTH)
    # (shape, parent link index + 1, joint position in the parent frame, joint axis, mass)
    links = [
        # Neck yaw pivot, then the head on the pitch joint (+ looks down).
        ((-1, -1), 0, (0, 0, d.neck_height), (0, 0, 1), 0.2),
        (shapes.link_shape("sphere", (d.head_radius,), (0, 0, d.head_above_neck)),
         NECK_YAW + 1, (0, 0, 0), (0, 1, 0), 4.5),
        # Right shoulder: flexion (axis -y: + swings the arm forward), abduction (axis -x: +
        # raises it sideways away from the body), then rotation about the upper arm.
        ((-1, -1), 0, (d.shoulder_back, -d.shoulder_width, d.shoulder_height), (0, -1, 0), 0.2),
        ((-1, -1), R_SHOULDER_FLEX + 1, (0, 0, 0), (-1, 0, 0), 0.2),
        (shapes.link_shape("capsule", (d.arm_radius, d.upper_arm - d.arm_radius),
                           (0, 0, -d.upper_arm / 2)), R_SHOULDER_ABD + 1, (0, 0, 0), (0, 0, 1),
         2.0),
        # Elbow (+ flexes the forearm forward) and wrist.
        (shapes.link_shape("capsule", (d.forearm_radius, d.forearm - d.forearm_radius),
                           (0, 0, -d.forearm / 2)), R_UPPER_ARM + 1, (0, 0, -d.upper_arm),
         (0, -1, 0), 1.2),
        (shapes.link_shape("sphere", (d.hand_radius,), (0, 0, -d.hand_radius)),
         R_FOREARM + 1, (0, 0, -d.forearm), (0, -1, 0), 0.4),
    ]
    # Centres of mass at the shape centres, so gravity acts on the limbs as it should.
    centre_of_mass = {HEAD: (0, 0, d.head_above_neck), R_UPPER_ARM: (0, 0, -d.upper_arm / 2),
                      R_FOREARM: (0, 0, -d.forearm / 2), R_HAND: (0, 0, -d.hand_radius)}
    centre_of_mass = [centre_of_mass.get(i, (0, 0, 0)) for i in range(len(links))]
    body = pb.createMultiBody(
        baseMass=0, baseCollisionShapeIndex=base_collision, baseVisualShapeIndex=base_visual,
        basePosition=position, baseOrientation=orientation,
        linkMasses=[link[4] for link in links],
        linkCollisionShapeIndices=[link[0][0] for link in links],
        linkVisualShapeIndices=[link[0][1] for link in links],
        linkPositions=[link[2] for link in links],
        linkOrientations=[_IDENTITY] * len(links),
        linkInertialFramePositions=centre_of_mass,
        linkInertialFrameOrientations=[_IDENTITY] * len(links),
        linkParentIndices=[link[1] for link in links],
        linkJointTypes=[pb.JOINT_REVOLUTE] * len(links),
        linkJointAxis=[link[3] for link in links],
        physicsClientId=client)
    for joint, target in enumerate(params.joint_targets):
        pb.resetJointState(body, joint, float(target), physicsClientId=client)
    for link in range(len(links)):
        pb.changeDynamics(body, link, lateralFriction=0.6, jointDamping=0.5,
                          physicsClientId=client)
        if links[link][0][0] == -1:
            # Shapeless pivot links get zero inertia from pybullet, which makes the chain
            # unstable once its motors are weak; give them a small, solid one.
            pb.changeDynamics(body, link, localInertiaDiagonal=(2e-3, 2e-3, 2e-3),
                              physicsClientId=client)
    # The mouth is just in front of the lips, a little below the head centre.
    mouth = np.array([d.head_radius + 0.012, 0.0, d.head_above_neck - 0.35 * d.head_radius])
    return Human(body=body, params=params, dims=d, posture=posture, mouth_in_head=mouth)

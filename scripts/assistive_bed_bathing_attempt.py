"""A first Bed Bathing demonstrator on the AssistiveGym fork, kept as a diagnosis (it does not
succeed, so `policystop.experts.assistive` has none for the task; docs/assistive-gym.md).

    python scripts/assistive_bed_bathing_attempt.py --assistive-gym PATH --seeds 0 1 2 \
        [--posture plain|search] [--orientation start|surface] [--tilts RAD [RAD ...]]
        [--side -1|1] [--zigzag AMPLITUDE PERIOD] [--gain G] [--wipe-speed M]
        [--approach-speed M] [--lift M]
    python scripts/assistive_bed_bathing_attempt.py --assistive-gym PATH --seeds 0 --side -1 \
        --reach RAD [RAD ...]

It lays the wiper's cloth (the link whose contacts the fork counts) on the right upper arm near
the shoulder and wipes to the wrist, back, and on for as many strokes as `--tilts` names, each on
the other side of the top, regulating the tool's force on the person. `--posture search` gives the
IK a null-space posture found by random restarts whose solutions at both ends of the arm keep the
robot's links from the elbow on clear of the bed, the nightstand and the person (checked by
resetting the joints, then undone); `--orientation surface` turns the cloth's face to the arm's
surface instead of keeping its start orientation; `--tilts` turns the start orientation about the
arm's direction (lifting the hand off the person), one turn per stroke, which picks the row of
targets it wipes; `--side` fixes the first stroke's side of the arm's top; `--zigzag` sweeps the
contact round the arm while wiping; `--lift` lifts the cloth off the arm to turn it between
strokes; `--gain` divides the joint error by G instead of the demonstrators' `ACTION_SCALE`.
Prints the geometry of the robot's mount, then per seed the targets counted against those a
success needs (and per row round the upper arm and forearm), the tool's mean distance from its
command while wiping, and the steps on which the person felt a force with none from the tool.
`--reach` prints instead how near the IK brings the cloth to its pose on the arm at each turn.
Runs in the compatibility mode.
"""

from __future__ import annotations

import argparse

import numpy as np
import pybullet as pb

from policystop.envs.assistive_gym import AssistiveGymAdapter
from policystop.envs.geometry import frame_from_axes, horizontal, rotation_matrix
from policystop.envs.robot import ACTION_SCALE
from policystop.experts.base import Waypoint, WaypointExpert
from policystop.experts.contact import PressRegulator
from policystop.experts.runner import expert_seed

UP = np.array([0.0, 0.0, 1.0])
CLOTH_LINK = 1
CLOTH_HALF_THICKNESS = 0.0025
FIRST_CHECKED_LINK = 3  # from the elbow on: the Jaco's base sits inside the nightstand's top
WIPE_END = 0.95


class BedBathingAttempt(WaypointExpert):
    def __init__(self, env: AssistiveGymAdapter, seed: int, args: argparse.Namespace):
        super().__init__(env, seed)
        self.args = args
        self.gain = args.gain
        self.contact_angle = float(self.rng.choice([-1, 1]) * self.rng.uniform(0.3, 0.45))
        if args.side:
            self.contact_angle = args.side * abs(self.contact_angle)
        self.start = float(self.rng.uniform(0.03, 0.10))
        self.regulator = PressRegulator(target_force=float(self.rng.uniform(2.0, 4.0)))
        self.phase, self.along = "above", self.start
        self.stroke = 0  # strokes run to the wrist and back in turn, the last one held at its end
        self.wiped = 0

    def reset(self) -> None:
        super().reset()
        fork = self.env.env
        position, orientation = self.env.tool_pose()
        cloth = pb.getLinkState(fork.tool.body, CLOTH_LINK, physicsClientId=fork.id)[0]
        inverse = pb.invertTransform(position, orientation)
        self.cloth_offset = np.asarray(pb.multiplyTransforms(*inverse, cloth, (0, 0, 0, 1))[0])
        self.start_orientation = orientation
        self.rest = (self.clear_posture() if self.args.posture == "search"
                     else self.env.joint_positions())

    def arm_line(self, fraction: float):
        fork = self.env.env
        human = fork.human
        shoulder, elbow, wrist = (np.asarray(human.get_pos_orient(link)[0]) for link in
                                  (human.right_shoulder, human.right_elbow, human.right_wrist))
        upper, lower = np.linalg.norm(elbow - shoulder), np.linalg.norm(wrist - elbow)
        distance = fraction * (upper + lower)
        if distance <= upper:
            return (shoulder + (elbow - shoulder) * distance / upper, (elbow - shoulder) / upper,
                    fork.upperarm_radius, upper + lower)
        return (elbow + (wrist - elbow) * (distance - upper) / lower, (wrist - elbow) / lower,
                fork.forearm_radius, upper + lower)

    def surface_target(self, fraction: float, depth: float):
        point, direction, radius, _ = self.arm_line(fraction)
        along = horizontal(direction)
        normal = (np.cos(self.contact_angle) * UP
                  + np.sin(self.contact_angle) * np.cross(UP, along))
        orientation = (frame_from_axes(along, normal) if self.args.orientation == "surface"
                       else self.start_orientation)
        tilt = self.args.tilts[self.stroke]
        if tilt:  # the tool turned about the arm's direction
            turn = pb.getQuaternionFromAxisAngle(along, tilt)
            orientation = np.asarray(pb.multiplyTransforms((0, 0, 0), turn, (0, 0, 0),
                                                           orientation)[1])
        cloth = point + normal * (radius + CLOTH_HALF_THICKNESS - depth)
        return cloth - rotation_matrix(orientation) @ self.cloth_offset, orientation

    def clear_posture(self, tries: int = 40) -> np.ndarray:
        fork, client = self.env.env, self.env.env.id
        robot = fork.robot
        start = self.env.joint_positions()
        poses = [self.surface_target(fraction, 0.0) for fraction in (self.start, WIPE_END)]
        obstacles = [fork.furniture.body, fork.human.body, fork.nightstand.body]
        saved = pb.saveState(physicsClientId=client)
        best, best_clearance = start, -np.inf
        for attempt in range(tries):
            rest = start if attempt == 0 else start + self.rng.uniform(-1.5, 1.5, start.shape)
            clearance = np.inf
            for position, orientation in poses:
                pb.restoreState(saved, physicsClientId=client)
                q = self.env.solve_ik(position, orientation, iterations=100, rest=rest)
                for joint, angle in zip(robot.right_arm_joint_indices, q):
                    pb.resetJointState(robot.body, joint, angle, physicsClientId=client)
                if np.linalg.norm(np.asarray(self.env.tool_pose_at_hand()[0]) - position) > 0.01:
                    clearance = -np.inf
                    break
                for body in obstacles:
                    points = pb.getClosestPoints(robot.body, body, 0.05, physicsClientId=client)
                    clearance = min([clearance] + [p[8] for p in points
                                                   if p[3] >= FIRST_CHECKED_LINK])
            if clearance > best_clearance:
                best, best_clearance = rest, clearance
            if clearance >= 0.05:
                break
        pb.restoreState(saved, physicsClientId=client)
        pb.removeState(saved, physicsClientId=client)
        return best

    def plan(self) -> Waypoint:
        force = self.env.signals.contacts(self.env.env)["tool"]
        if self.phase in ("above", "descend"):
            above = -0.07 if self.stroke == 0 else -self.args.lift
            depth, speed, tolerance = ((above, self.args.approach_speed, 0.01)
                                       if self.phase == "above"
                                       else (0.005, 0.006, 0.003))
            waypoint = Waypoint(*self.surface_target(self.along, depth), speed=speed,
                                tolerance=tolerance)
            if self.reached(waypoint) or (self.phase == "descend" and force > 0.5):
                self.phase = "descend" if self.phase == "above" else "wipe"
            return waypoint
        depth = self.regulator.update(force)
        if self.args.zigzag:  # the cloth swept round the arm while it advances
            amplitude, period = self.args.zigzag
            self.wiped += 1
            self.contact_angle = amplitude * np.sin(2 * np.pi * self.wiped / period)
        step = self.args.wipe_speed / self.arm_line(self.along)[3]
        forward = self.stroke % 2 == 0
        self.along = (min(self.along + step, WIPE_END) if forward
                      else max(self.along - step, self.start))
        if self.along in (WIPE_END, self.start) and self.stroke + 1 < len(self.args.tilts):
            self.stroke += 1
            self.contact_angle = -self.contact_angle
            if self.args.lift:  # turned in the air, not against the arm's friction
                self.phase = "above"
        return Waypoint(*self.surface_target(self.along, depth), speed=0.02, tolerance=0.002)


def report_reach(env: AssistiveGymAdapter, expert: BedBathingAttempt, tilts) -> None:
    """For each turn, how far the IK's solution (joints reset to it, from the posture searched for
    that turn) leaves the cloth from its pose on the arm's surface near the shoulder, at the middle
    and near the wrist, and which robot links then overlap the bed, nightstand or person."""
    fork = env.env
    robot, client = fork.robot, fork.id
    obstacles = [fork.furniture.body, fork.human.body, fork.nightstand.body]
    saved = pb.saveState(physicsClientId=client)
    for tilt in tilts:
        expert.args.tilts = [tilt]
        rest = expert.clear_posture()
        for fraction in (0.1, 0.5, 0.9):
            position, orientation = expert.surface_target(fraction, 0.0)
            pb.restoreState(saved, physicsClientId=client)
            q = env.solve_ik(position, orientation, iterations=100, rest=rest)
            for joint, angle in zip(robot.right_arm_joint_indices, q):
                pb.resetJointState(robot.body, joint, angle, physicsClientId=client)
            reached = np.asarray(env.tool_pose_at_hand()[0])
            overlapping = sorted({p[3] for body in obstacles for p in
                                  pb.getClosestPoints(robot.body, body, 0.0,
                                                      physicsClientId=client)})
            print(f"turn {tilt:+.1f} rad, {fraction:.0%} of the way to the wrist: the cloth "
                  f"{np.linalg.norm(reached - position) * 100:.1f} cm from its pose, robot links "
                  f"overlapping {overlapping or 'none'}")
    pb.restoreState(saved, physicsClientId=client)
    pb.removeState(saved, physicsClientId=client)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--assistive-gym", required=True, help="a checkout of the fork")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--posture", choices=("plain", "search"), default="search")
    parser.add_argument("--orientation", choices=("start", "surface"), default="start")
    parser.add_argument("--gain", type=float, default=ACTION_SCALE)
    parser.add_argument("--tilts", type=float, nargs="+", default=[0.0, 0.0],
                        help="rad, one per stroke: the start orientation turned about the arm's "
                             "direction, which row the stroke wipes")
    parser.add_argument("--side", type=int, choices=(-1, 0, 1), default=0,
                        help="the first stroke's side of the top (0: drawn by the seed)")
    parser.add_argument("--zigzag", type=float, nargs=2, default=None,
                        metavar=("AMPLITUDE", "PERIOD"),
                        help="sweep the contact round the arm (rad, steps) while wiping")
    parser.add_argument("--wipe-speed", type=float, default=0.004, help="m per step")
    parser.add_argument("--lift", type=float, default=0.0,
                        help="m: between strokes the cloth rises this far off the arm and comes "
                             "down again turned (0: it turns on the arm)")
    parser.add_argument("--approach-speed", type=float, default=0.01,
                        help="m per step, to above the arm")
    parser.add_argument("--reach", type=float, nargs="+", default=None, metavar="RAD",
                        help="print how far the IK reaches the cloth's pose at each of these "
                             "turns (on the first seed) instead of running the episodes")
    args = parser.parse_args()
    env = AssistiveGymAdapter("bed_bathing", fork_path=args.assistive_gym, compat=True)
    if args.reach:
        env.reset(seed=args.seeds[0])
        expert = BedBathingAttempt(env, expert_seed(args.seeds[0]), args)
        expert.reset()
        report_reach(env, expert, args.reach)
        return
    for seed in args.seeds:
        observation, _ = env.reset(seed=seed)
        fork = env.env
        if seed == args.seeds[0]:
            base = pb.getBasePositionAndOrientation(fork.robot.body, physicsClientId=fork.id)[0]
            top = pb.getAABB(fork.nightstand.body, -1, physicsClientId=fork.id)[1][2]
            print(f"robot base z {base[2]:.2f} m, nightstand top z {top:.2f} m")
        expert = BedBathingAttempt(env, expert_seed(seed), args)
        expert.reset()
        targets = {segment: [tuple(t) for t in getattr(fork, f"targets_pos_on_{segment}")]
                   for segment in ("upperarm", "forearm")}
        lags, untooled = [], 0
        for step in range(env.max_steps):
            observation, _, terminated, truncated, info = env.step(expert.act(observation))
            if expert.phase.startswith("wipe"):
                lags.append(np.linalg.norm(env.tool_pose()[0] - expert.commanded_position))
            untooled += info["force_on_human"] > 0 and info["tool_force"] == 0
            if terminated or truncated:
                break
        needed = int(np.ceil(fork.total_target_count * fork.config("task_success_threshold")))
        print(f"seed {seed}: targets {fork.task_success} of {needed} needed, success "
              f"{info['success']}, steps {step + 1}, wiping from step "
              f"{step + 1 - len(lags) if lags else '-'}, tool-to-command "
              f"{np.mean(lags) if lags else float('nan'):.3f} m, "
              f"steps with force on the person and none from the tool {untooled}")
        for segment, start in targets.items():
            left = getattr(fork, f"targets_pos_on_{segment}")
            print(f"  {segment} rows wiped: {wiped_rows(start, left)}")


def wiped_rows(start, left) -> str:
    """The targets wiped per row round the limb ("angle°: wiped/all", the angle in the limb's own
    frame): the fork lays them in rows 3 cm apart round the arm, and a flat cloth wipes a row."""
    remaining = {tuple(t) for t in left}
    rows: dict[int, list[int]] = {}
    for target in start:
        row = rows.setdefault(int(round(np.degrees(np.arctan2(target[1], target[0])))), [0, 0])
        row[0] += target not in remaining
        row[1] += 1
    return " ".join(f"{angle}°: {wiped}/{count}" for angle, (wiped, count) in sorted(rows.items()))


if __name__ == "__main__":
    main()

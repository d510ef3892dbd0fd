"""Where the fork's Scratch Itch demonstrator fails: per seed, whether it succeeds, the scratches
the fork counted (25 needed), which way the itch faces (the cosine between the scratcher's
pointing direction at the start and the limb's inward normal at the itch: 1 when the tip points
straight into the skin, below 0 when the itch faces away from the robot), how near the tip came
to the itch, what the tool first touched, and the phase it ended in.

    python scripts/assistive_scratch_itch_diagnosis.py --assistive-gym PATH --seeds 0 1 2 ...

Runs in the compatibility mode (docs/assistive-gym.md).
"""

from __future__ import annotations

import argparse

import numpy as np
import pybullet as pb

from policystop.envs.assistive_gym import AssistiveGymAdapter
from policystop.envs.geometry import rotation_matrix
from policystop.experts import make_expert
from policystop.experts.runner import expert_seed

LIMBS = {5: "upper arm", 7: "forearm"}  # the fork's right shoulder and elbow links


def touched(fork, expert, step: int) -> str:
    """What ended the descent: the tool's links in contact with the person, and the tip's
    distance from the itch then."""
    links = sorted({point[3] for point in pb.getContactPoints(fork.tool.body, fork.human.body,
                                                               physicsClientId=fork.id)})
    names = ["tip" if link == expert.tip_link else f"tool link {link}" for link in links]
    tip = pb.getLinkState(fork.tool.body, expert.tip_link, physicsClientId=fork.id)[0]
    return (f"at step {step + 1} with {'+'.join(names) or 'nothing now'}, the tip "
            f"{np.linalg.norm(np.asarray(tip) - fork.target_pos) * 100:.1f} cm from the itch")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--assistive-gym", required=True, help="a checkout of the fork")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(20)))
    args = parser.parse_args()
    env = AssistiveGymAdapter("scratch_itch", fork_path=args.assistive_gym, compat=True)
    for seed in args.seeds:
        observation, _ = env.reset(seed=seed)
        fork = env.env
        expert = make_expert(env, expert_seed(seed))
        expert.reset()
        pointing = rotation_matrix(expert.orientation) @ expert.tip_offset
        facing = float(pointing @ -expert.itch()[2] / np.linalg.norm(pointing))
        nearest, touch = np.inf, "never"
        for step in range(env.max_steps):
            phase = expert.phase
            observation, _, terminated, truncated, info = env.step(expert.act(observation))
            tip = pb.getLinkState(fork.tool.body, expert.tip_link, physicsClientId=fork.id)[0]
            nearest = min(nearest, float(np.linalg.norm(np.asarray(tip) - fork.target_pos)))
            if phase == "descend" and expert.phase == "tap":
                touch = touched(fork, expert, step)
            if terminated or truncated:
                break
        print(f"seed {seed}: success {info['success']}, scratches {fork.task_success}, itch "
              f"facing {facing:+.2f}, {LIMBS.get(fork.limb, fork.limb)}, touched {touch}, tip at "
              f"least {nearest * 100:.1f} cm from the itch, steps {step + 1}, ended in "
              f"{expert.phase}")


if __name__ == "__main__":
    main()

"""Where the fork's Scratch Itch demonstrator fails: per seed, whether it succeeds, the scratches
the fork counted (25 needed), which way the itch faces (the cosine between the scratcher's
pointing direction at the start and the limb's inward normal at the itch: 1 when the tip points
straight into the skin, below 0 when the itch faces away from the robot), how near the tip came
to the itch, what the tool first touched, and the phase it ended in.

    python scripts/assistive_scratch_itch_diagnosis.py --assistive-gym PATH --seeds 0 1 2 ...
        [--policy CHECKPOINT] [--trace STEPS]
    python scripts/assistive_scratch_itch_diagnosis.py --store ROLLOUTS.zarr ...

`--policy` runs a diffusion policy (`train-policy`'s checkpoint) instead of the demonstrator;
`--trace` prints, for the first STEPS steps with the tip within 5 cm of the itch, whether the
fork counted a scratch (C) and the tip's offset from the itch along the limb and along its
outward normal (cm), then the force on the tool (N): `C+1.1/-0.2/0.9`. `--store` summarises
recorded episodes instead (demonstrations or rollouts, no fork needed): how many brought the tip
within 3 and 1.5 cm of the itch (the fork's observation carries the tip-to-itch vector in columns
7-9), from which step, and the most scratches counted.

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
from policystop.policy.diffusion import DiffusionPolicy
from policystop.policy.runner import PolicyController

LIMBS = {5: "upper arm", 7: "forearm"}  # the fork's right shoulder and elbow links
TIP_TO_ITCH = slice(7, 10)  # after the tip's position (3) and orientation (4)
SCRATCHES_NEEDED = 25


def summarise(path: str) -> None:
    from policystop.data import EpisodeStore

    store = EpisodeStore(path)
    nearest, first, scratches = [], [], []
    for episode in store:
        distance = np.linalg.norm(episode.state[:, TIP_TO_ITCH], axis=1)
        nearest.append(distance.min())
        close = np.flatnonzero(distance < 0.03)
        if close.size:
            first.append(close[0])
        if "progress" in episode.data:  # recorded by rollouts, not by `collect`
            scratches.append(round(float(np.max(episode.data["progress"])) * SCRATCHES_NEEDED))
    nearest = np.array(nearest)
    print(f"{path}: {len(store)} episodes, {sum(e.meta['success'] for e in store)} successes, "
          f"{sum(bool(e.meta.get('unsafe')) for e in store)} unsafe; the tip within 3 cm of the "
          f"itch in {(nearest < 0.03).sum()} (from a median step {np.median(first) if first else '-'}),"
          f" within 1.5 cm in {(nearest < 0.015).sum()}; most scratches "
          f"{sorted(scratches)[-5:][::-1] if scratches else 'not recorded'}")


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
    parser.add_argument("--assistive-gym", help="a checkout of the fork")
    parser.add_argument("--store", nargs="+", help="recorded episodes to summarise instead")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(20)))
    parser.add_argument("--policy", help="a diffusion policy's checkpoint to run instead")
    parser.add_argument("--trace", type=int, default=0, metavar="STEPS")
    args = parser.parse_args()
    if args.store:
        for path in args.store:
            summarise(path)
        return
    if not args.assistive_gym:
        parser.error("--assistive-gym is needed unless --store is given")
    env = AssistiveGymAdapter("scratch_itch", fork_path=args.assistive_gym, compat=True)
    controller = (PolicyController(DiffusionPolicy.from_checkpoint(args.policy))
                  if args.policy else None)
    for seed in args.seeds:
        observation, _ = env.reset(seed=seed)
        fork = env.env
        expert = make_expert(env, expert_seed(seed))  # under a policy: the itch's geometry only
        expert.reset()
        if controller is not None:
            controller.reset(seed)
        pointing = rotation_matrix(expert.orientation) @ expert.tip_offset
        facing = float(pointing @ -expert.itch()[2] / np.linalg.norm(pointing))
        nearest, touch, trace = np.inf, "never", []
        for step in range(env.max_steps):
            phase, counted = expert.phase, fork.task_success
            act = controller.act if controller is not None else expert.act
            observation, _, terminated, truncated, info = env.step(act(observation))
            tip = np.asarray(pb.getLinkState(fork.tool.body, expert.tip_link,
                                             physicsClientId=fork.id)[0])
            target, axis, normal = expert.itch()
            nearest = min(nearest, float(np.linalg.norm(tip - target)))
            if controller is None and phase == "descend" and expert.phase == "tap":
                touch = touched(fork, expert, step)
            if np.linalg.norm(tip - target) < 0.05 and len(trace) < args.trace:
                trace.append(f"{'C' if fork.task_success > counted else '.'}"
                             f"{(tip - target) @ axis * 100:+.1f}/"
                             f"{(tip - target) @ normal * 100:+.1f}/"
                             f"{env.signals.contacts(fork)['tool']:.1f}")
            if terminated or truncated:
                break
        actor = (f"touched {touch}, " if controller is None else "the policy, ")
        ended = f", ended in {expert.phase}" if controller is None else ""
        print(f"seed {seed}: success {info['success']}, scratches {fork.task_success}, itch "
              f"facing {facing:+.2f}, {LIMBS.get(fork.limb, fork.limb)}, {actor}tip at "
              f"least {nearest * 100:.1f} cm from the itch, steps {step + 1}{ended}")
        if trace:
            print("  " + " ".join(trace))


if __name__ == "__main__":
    main()

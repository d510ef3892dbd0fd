"""Print what the AssistiveGym fork's four Jaco envs return (structure, sizes, info keys) as JSON.

    python scripts/assistive_gym_probe.py --assistive-gym PATH [--compat] > interface.json

client-py/tests/envs/fork_interface.json is this command's output on the fork (7893a11, PyPI
pybullet 3.2.7, --compat); the tests hold the fake to it (docs/assistive-gym.md).
"""

import argparse
import json

from policystop.envs.assistive_gym import describe_fork_interface, fork_maker

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--assistive-gym", required=True, help="a checkout of the fork")
parser.add_argument("--compat", action="store_true", help="the compatibility mode")
args = parser.parse_args()
print(json.dumps(describe_fork_interface(fork_maker(args.assistive_gym, args.compat)), indent=1))

"""Failover across replicas: bench/failover.py's drill against two real server processes, balanced
by grpc's own round_robin policy over both addresses (the compose fleet runs the same drill
behind HAProxy: deploy/test-compose.sh --fleet). One replica is killed with SIGKILL while the
robots stream; the drill checks that every robot on it reopens on the survivor and replays (one
waiting for an answer is answered STOP from the broken stream, never a missed deadline), no step
is lost or doubled, every score equals the
uninterrupted run's, the survivor's robots see nothing, and the restarted replica takes new
streams again."""

from __future__ import annotations

import json
import signal

from bench import failover
from tests.fixtures import make_bundles as mb
from tests.servers import start_server
from tests.test_faults import copy_bundles


def test_killing_a_replica_loses_no_step_and_its_robots_resume_on_the_survivor(fixtures,
                                                                               server_logs,
                                                                               tmp_path):
    models = copy_bundles(fixtures, tmp_path / "models", mb.RUNMAX)
    a = start_server(models, server_logs, "replica-a", "--replica-id", "replica-a")
    b = start_server(models, server_logs, "replica-b", "--replica-id", "replica-b")
    port_b = int(b.target.rsplit(":", 1)[1])
    restarted = []

    def kill():
        b.signal(signal.SIGKILL)
        b.process.wait(10)

    def restart():
        restarted.append(start_server(models, server_logs, "replica-b-restarted",
                                      "--replica-id", "replica-b", port=port_b))

    try:
        report = failover.drill(f"ipv4:{a.target},{b.target}", "replica-b", kill, restart,
                                robots=16, steps=40, hz=20.0, kill_after_s=0.8, seed=3,
                                detector=mb.RUNMAX, rejoin_timeout_s=60.0,
                                # A list of addresses is no valid :authority: name one.
                                channel_options=[("grpc.lb_policy_name", "round_robin"),
                                                 ("grpc.default_authority", "localhost")])
    finally:
        for server in (a, b, *restarted):
            server.stop()
    text = json.dumps(report, indent=2)
    assert report["verdict"] == "PASS", text
    assert report["reference_streams_per_replica"].keys() == {"replica-a", "replica-b"}, text
    assert report["robots_on_victim"] >= 1 and report["robots_on_survivors"] >= 1, text
    assert report["steps_accepted"] == report["steps_expected"] == 16 * 40, text
    assert report["steps_lost"] == 0 and report["steps_doubled"] == 0, text
    assert report["survivor_fail_closed"] == 0, text
    assert report["resumed_on"] == ["replica-a"], text
    assert report["rejoin"]["rejoined"], text


def test_the_drill_check_finds_lost_doubled_and_changed_steps_and_a_survivor_that_failed():
    reference = failover.RobotRun(0, replicas=["a"], scores={0: 1.0, 1: 2.0, 2: 3.0},
                                  accepted={0: 1, 1: 1, 2: 1})
    clean = failover.RobotRun(0, replicas=["b", "a"], scores={0: 1.0, 1: 2.0, 2: 3.0},
                              accepted={0: 1, 1: 1, 2: 1}, replica_at_kill="b", resumed=True,
                              fail_closed=[{"index": 1, "cause": "UNAVAILABLE"}])
    assert failover.check_robot(reference, clean, 3, victim="b") == []

    lost = failover.RobotRun(0, replicas=["b", "a"], scores={0: 1.0, 2: 3.0},
                             accepted={0: 1, 2: 2}, replica_at_kill="b", resumed=True,
                             fail_closed=[{"index": 1, "cause": "UNAVAILABLE"}])
    problems = failover.check_robot(reference, lost, 3, victim="b")
    assert any("never accepted: [1]" in p for p in problems), problems
    assert any("accepted twice: [2]" in p for p in problems), problems

    changed = failover.RobotRun(0, replicas=["a"], scores={0: 1.0, 1: 2.001, 2: 3.0},
                                accepted={0: 1, 1: 1, 2: 1}, replica_at_kill="a",
                                fail_closed=[{"index": 2, "cause": "DEADLINE_EXCEEDED"}])
    problems = failover.check_robot(reference, changed, 3, victim="b")
    assert any("scores differ" in p for p in problems), problems
    assert any("surviving replica a yet failed closed" in p for p in problems), problems

    between_steps = failover.RobotRun(0, replicas=["b", "a"], scores=dict(reference.scores),
                                      accepted={0: 1, 1: 1, 2: 1}, replica_at_kill="b",
                                      resumed=True)
    assert failover.check_robot(reference, between_steps, 3, victim="b") == []

    stuck = failover.RobotRun(0, replicas=["b"], scores=dict(reference.scores),
                              accepted={0: 1, 1: 1, 2: 1}, replica_at_kill="b",
                              fail_closed=[{"index": 1, "cause": "DEADLINE_EXCEEDED"}])
    problems = failover.check_robot(reference, stuck, 3, victim="b")
    assert any("not a broken stream" in p for p in problems), problems
    assert any("did not resume on a surviving replica" in p for p in problems), problems

"""Failover drill: simulated robots stream StopCheck episodes through a balancer in front of
several server replicas; one replica is killed (SIGKILL) mid-episode, then brought back.

    python -m bench.failover --target 127.0.0.1:PORT --victim REPLICA_ID \\
        --kill 'docker kill -s KILL CONTAINER' --restart 'docker start CONTAINER'

Run from the repository root. `--target` is the balancer (deploy/docker-compose.yml, profile
"fleet"; deploy/test-compose.sh --fleet runs this drill); `drill()` also takes the replicas
themselves as `ipv4:A,B` behind gRPC's own round_robin policy (tests/test_failover.py). Replicas
are told apart by the `policystop-replica` header their responses carry (`--replica-id`).

1. Reference: every robot streams its episode (seeded; `--seed`) without any fault; its scores
   are the uninterrupted run.
2. Drill: the same episodes again, every robot at `--hz`; after `--kill-after-s` the kill command
   runs. A robot whose stream was on the victim reconnects through the balancer to another
   replica and replays its accepted steps there (the client checks every replayed score). If it
   was waiting for an answer when the replica died, that step is answered with a fail-closed STOP
   from the broken stream (never from a missed deadline), which it lifts once resumed; if it was
   between two steps, the reopen happens before its next step needs an answer, so no step of it
   goes unanswered (the report counts both). A robot on a surviving replica must see no
   fail-closed decision and no rejected step at all.
3. Rejoin: the restart command runs; new sessions are opened until one lands on the victim again
   (bounded by `--rejoin-timeout-s`).

Checks, for every robot: each step index accepted exactly once (none lost, none doubled), and
every score within the replay tolerance of the reference (`replay_matches`: 1e-5 relative).
Prints a JSON report; exit status 0 when every check passed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from policystop.client import StopCheckClient
from policystop.client.ledger import replay_matches
from policystop.client.values import FailClosedCause, StopReason

# Causes that mean "the stream broke", as opposed to "no answer in time".
BREAK_CAUSES = frozenset({FailClosedCause.UNAVAILABLE, FailClosedCause.RPC_ERROR,
                          FailClosedCause.STREAM_ENDED})


@dataclasses.dataclass
class Episode:
    obs: np.ndarray
    act: np.ndarray
    plan: np.ndarray | None


def make_episodes(robots: int, steps: int, obs_dim: int, act_dim: int, plan_steps: int,
                  seed: int) -> list[Episode]:
    """One seeded episode per robot: small smooth random walks, so the scores stay ordinary."""
    episodes = []
    for r in range(robots):
        rng = np.random.default_rng([seed, r])
        obs = np.cumsum(0.02 * rng.standard_normal((steps, obs_dim)), axis=0).astype(np.float32)
        act = (0.1 * rng.standard_normal((steps, act_dim))).astype(np.float32)
        plan = ((0.1 * rng.standard_normal((steps, plan_steps, act_dim))).astype(np.float32)
                if plan_steps else None)
        episodes.append(Episode(obs, act, plan))
    return episodes


@dataclasses.dataclass
class RobotRun:
    """What one robot saw in one pass."""

    robot: int
    replicas: list[str | None] = dataclasses.field(default_factory=list)  # the stream's, in order
    scores: dict[int, float | None] = dataclasses.field(default_factory=dict)
    accepted: dict[int, int] = dataclasses.field(default_factory=dict)
    fail_closed: list[dict] = dataclasses.field(default_factory=list)
    rejected: list[str] = dataclasses.field(default_factory=list)
    errors: list[str] = dataclasses.field(default_factory=list)
    replica_at_kill: str | None = None
    resumed: bool = False


def stream_robot(client: StopCheckClient, detector: str, episode_id: str, robot: int,
                 episode: Episode, period_s: float, reconnect_timeout_s: float,
                 killed: threading.Event | None, record: RobotRun) -> None:
    """Streams one episode at `period_s` (0: as fast as answered), asking about a step again
    after a fail-closed answer until the server accepts it."""
    try:
        session = client.open_session(detector, episode_id, reconnect=True)
    except Exception as error:  # noqa: BLE001 -- the report says what went wrong
        record.errors.append(f"open: {error!r}")
        return
    record.replicas.append(session.replica)
    tick = time.monotonic()
    t, steps = 0, len(episode.obs)
    give_up = time.monotonic() + steps * period_s + 10 * reconnect_timeout_s
    while t < steps:
        plan = None if episode.plan is None else episode.plan[t]
        decision = session.step(episode.obs[t], episode.act[t], index=t, planned_actions=plan)
        if decision.fail_closed:
            record.fail_closed.append({"index": t, "cause": str(decision.fail_closed_cause),
                                       "detail": decision.detail[:200],
                                       "after_kill": bool(killed is not None and killed.is_set())})
            if time.monotonic() > give_up:
                record.errors.append(f"step {t}: not resumed in time: {decision.detail[:200]}")
                break
            # Wait for the stream to come back (reopened and replayed), then ask about step t again.
            session.reconnect(reconnect_timeout_s)
        elif not decision.accepted:
            record.rejected.append(f"step {t}: {decision.reason} {decision.detail[:200]}")
            break
        else:
            record.accepted[t] = record.accepted.get(t, 0) + 1
            record.scores[t] = decision.score
            t += 1
        if not session.broken and session.replica != record.replicas[-1]:
            record.replicas.append(session.replica)
            record.resumed = True
        if decision.reason == StopReason.FAIL_CLOSED:
            # The stream is live again: this robot's own fail-closed stop is lifted (the drill
            # judges going on safe; a stop the server decided would stay).
            session.resume()
        if period_s > 0:
            tick += period_s
            time.sleep(max(0.0, tick - time.monotonic()))
    session.close()


def run_pass(client: StopCheckClient, detector: str, episodes: list[Episode], tag: str,
             period_s: float, reconnect_timeout_s: float, fault: Callable[[], None] | None = None,
             fault_after_s: float = 0.0) -> list[RobotRun]:
    """All robots at once; `fault` runs `fault_after_s` into the pass."""
    records = [RobotRun(r) for r in range(len(episodes))]
    killed = threading.Event() if fault is not None else None
    threads = [threading.Thread(target=stream_robot, daemon=True, name=f"robot-{r}",
                                args=(client, detector, f"{tag}-robot-{r}", r, episodes[r],
                                      period_s, reconnect_timeout_s, killed, records[r]))
               for r in range(len(episodes))]
    for thread in threads:
        thread.start()
    if fault is not None:
        time.sleep(fault_after_s)
        # Which replica each robot is on, before anything breaks.
        for record in records:
            record.replica_at_kill = record.replicas[-1] if record.replicas else None
        killed.set()
        fault()
    for thread in threads:
        thread.join()
    return records


def command(text: str) -> Callable[[], None]:
    argv = shlex.split(text)

    def run() -> None:
        subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)
    return run


def check_robot(reference: RobotRun, drill: RobotRun, steps: int, victim: str) -> list[str]:
    problems = []
    if drill.errors or drill.rejected:
        problems += drill.errors + drill.rejected
    lost = [t for t in range(steps) if drill.accepted.get(t, 0) == 0]
    doubled = [t for t, n in drill.accepted.items() if n > 1]
    if lost:
        problems.append(f"steps never accepted: {lost[:10]}{'...' if len(lost) > 10 else ''}")
    if doubled:
        problems.append(f"steps accepted twice: {doubled[:10]}")
    differ = [t for t in range(steps) if t in drill.scores and t in reference.scores
              and not replay_matches(reference.scores[t], drill.scores[t])]
    if differ:
        t = differ[0]
        problems.append(f"{len(differ)} scores differ from the uninterrupted run, first at step {t}: "
                        f"{drill.scores[t]} vs {reference.scores[t]}")
    on_victim = drill.replica_at_kill == victim
    if on_victim:
        # A robot waiting for an answer when the replica died is answered STOP by its client; one
        # between two steps reopens and replays before its next step needs an answer, so no step
        # of it goes unanswered and there is nothing to stop. Either way, never a missed deadline.
        if drill.fail_closed and drill.fail_closed[0]["cause"] not in {str(c) for c in BREAK_CAUSES}:
            problems.append(f"first fail-closed stop was {drill.fail_closed[0]['cause']}, not a "
                            "broken stream")
        if not drill.resumed or drill.replicas[-1] == victim:
            problems.append(f"did not resume on a surviving replica: {drill.replicas}")
    elif drill.fail_closed:
        problems.append(f"on surviving replica {drill.replica_at_kill} yet failed closed: "
                        f"{drill.fail_closed[:2]}")
    return problems


def rejoin(client: StopCheckClient, detector: str, victim: str, episode: Episode,
           timeout_s: float) -> dict:
    """Opens short sessions until one lands on the victim; how many it took and how long."""
    start = time.monotonic()
    opened, seen = 0, {}
    while time.monotonic() - start < timeout_s:
        try:
            session = client.open_session(detector, f"rejoin-{opened}")
        except Exception:  # noqa: BLE001 -- still starting: try again
            time.sleep(0.2)
            continue
        opened += 1
        replica = session.replica
        seen[replica] = seen.get(replica, 0) + 1
        plan = None if episode.plan is None else episode.plan[0]
        decision = session.step(episode.obs[0], episode.act[0], planned_actions=plan)
        session.close()
        if replica == victim and decision.accepted:
            return {"rejoined": True, "after_s": round(time.monotonic() - start, 2),
                    "sessions_opened": opened, "replicas_seen": seen}
        time.sleep(0.1)
    return {"rejoined": False, "after_s": round(time.monotonic() - start, 2),
            "sessions_opened": opened, "replicas_seen": seen}


def drill(target: str, victim: str, kill: Callable[[], None], restart: Callable[[], None], *,
          robots: int = 32, steps: int = 100, hz: float = 10.0, kill_after_s: float = 3.0,
          seed: int = 0, detector: str | None = None, step_deadline_s: float = 1.0,
          reconnect_timeout_s: float = 5.0, rejoin_timeout_s: float = 120.0,
          channel_options: Sequence[tuple[str, object]] | None = None) -> dict:
    with StopCheckClient(target, step_deadline_s=step_deadline_s, reconnect=True,
                         channel_options=channel_options) as client:
        infos = [d for d in client.list_detectors() if d.calibration is not None]
        if detector is not None:
            infos = [d for d in infos if d.name == detector]
        if not infos:
            raise SystemExit(f"no calibrated detector{' ' + detector if detector else ''} to stream to")
        info = infos[0]
        steps = min(steps, info.max_horizon)
        episodes = make_episodes(robots, steps, info.obs_dim, info.act_dim, info.plan_steps, seed)
        reference = run_pass(client, info.name, episodes, f"reference-{seed}", 0.0,
                                reconnect_timeout_s)
        ref_problems = [f"robot {r.robot}: {p}" for r in reference
                        for p in (r.errors + r.rejected + [f"failed closed: {f}" for f in r.fail_closed])]
        records = run_pass(client, info.name, episodes, f"drill-{seed}", 1.0 / hz,
                                     reconnect_timeout_s, kill, kill_after_s)
        problems = {r.robot: check_robot(reference[r.robot], r, steps, victim) for r in records}
        on_victim = [r.robot for r in records if r.replica_at_kill == victim]
        if not on_victim:
            problems[-1] = [f"no robot was on {victim} when it was killed: the drill tested nothing"]
        restart()
        back = rejoin(client, info.name, victim, episodes[0], rejoin_timeout_s)
        if not back["rejoined"]:
            problems[-2] = [f"{victim} did not take new streams within {rejoin_timeout_s} s"]
    failed = {k: v for k, v in problems.items() if v}
    replicas_reference: dict[str, int] = {}
    for r in reference:
        key = str(r.replicas[0] if r.replicas else None)
        replicas_reference[key] = replicas_reference.get(key, 0) + 1
    return {
        "verdict": "PASS" if not failed and not ref_problems else "FAIL",
        "target": target, "victim": victim, "detector": info.name, "kind": info.kind,
        "robots": robots, "steps": steps, "hz": hz, "seed": seed, "kill_after_s": kill_after_s,
        "reference_streams_per_replica": replicas_reference,
        "robots_on_victim": len(on_victim),
        "robots_on_survivors": robots - len(on_victim),
        "steps_accepted": sum(sum(r.accepted.values()) for r in records),
        "steps_expected": robots * steps,
        "steps_lost": sum(1 for r in records for t in range(steps) if r.accepted.get(t, 0) == 0),
        "steps_doubled": sum(n - 1 for r in records for n in r.accepted.values() if n > 1),
        "survivor_fail_closed": sum(len(r.fail_closed) for r in records if r.robot not in on_victim),
        "victim_robots_stopped": sum(1 for r in records if r.robot in on_victim and r.fail_closed),
        "victim_robots_resumed_between_steps": sum(1 for r in records
                                                   if r.robot in on_victim and not r.fail_closed),
        "victim_fail_closed_causes": sorted({f["cause"] for r in records if r.robot in on_victim
                                             for f in r.fail_closed}),
        "max_score_difference": max((abs(r.scores[t] - reference[r.robot].scores[t])
                                     for r in records for t in r.scores
                                     if r.scores[t] is not None
                                     and reference[r.robot].scores.get(t) is not None),
                                    default=None),
        "resumed_on": sorted({str(r.replicas[-1]) for r in records if r.robot in on_victim}),
        "rejoin": back,
        "reference_problems": ref_problems[:10],
        "problems": {str(k): v for k, v in failed.items()},
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--target", required=True, help="the balancer, HOST:PORT")
    parser.add_argument("--victim", required=True, help="the replica id of the one to kill")
    parser.add_argument("--kill", required=True, help="command that kills the victim (SIGKILL)")
    parser.add_argument("--restart", required=True, help="command that starts it again")
    parser.add_argument("--robots", type=int, default=32)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--hz", type=float, default=10.0)
    parser.add_argument("--kill-after-s", type=float, default=3.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--detector", help="default: the first calibrated one, by name")
    parser.add_argument("--step-deadline-s", type=float, default=1.0)
    parser.add_argument("--rejoin-timeout-s", type=float, default=120.0)
    parser.add_argument("--report", help="also write the JSON report here")
    args = parser.parse_args(argv)
    report = drill(args.target, args.victim, command(args.kill), command(args.restart),
                   robots=args.robots, steps=args.steps, hz=args.hz,
                   kill_after_s=args.kill_after_s, seed=args.seed, detector=args.detector,
                   step_deadline_s=args.step_deadline_s, rejoin_timeout_s=args.rejoin_timeout_s)
    text = json.dumps(report, indent=2)
    print(text)
    if args.report:
        with open(args.report, "w") as f:
            f.write(text + "\n")
    return 0 if report["verdict"] == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())

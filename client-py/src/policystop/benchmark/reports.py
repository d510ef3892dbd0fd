"""The benchmark's own report files: the policy report (`<report>/<task>/policy.{md,json}`), the
guarded rollouts' table (`deployment.{md,csv,json}`) and the run's `summary.{md,json}` with its
seeds and versions. The evaluation and the paper comparison write their own files."""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import subprocess
from dataclasses import asdict
from pathlib import Path

from policystop.benchmark.presets import (CALIBRATION_SEED_START, DYNAMICS_SEED_START,
                                          TEST_SEED_START, BenchmarkConfig, Preset)
from policystop.benchmark.stages import TaskPaths
from policystop.envs.registry import describe_source
from policystop.horizon import EARLY_STOP_STEP, MAX_EPISODE_STEPS
from policystop.paper_reference import sampling_verdict, verdict


def write_policy_report(paths: TaskPaths, out: Path, seed: int,
                        demonstrations: str | None = None) -> str:
    """The policy's outcomes on the test set and its cost; returns the Markdown it wrote.
    `demonstrations`: which source made the demonstrations (`sources.describe`)."""
    import torch

    from policystop.policy.benchmark import summarize_test_set, time_env_rollout, time_policy_call
    from policystop.policy.diffusion import DiffusionPolicy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one policy on one core, as a rollout worker runs it
    try:
        policy = DiffusionPolicy.from_checkpoint(paths.policy)
        call = time_policy_call(policy, 50, seed)
        episode = time_env_rollout(policy, paths.task, seed)
    finally:
        torch.set_num_threads(threads)
    report = {"task": paths.task, "test": summarize_test_set(paths.test), "policy_call": call,
              "episode": episode, "config": {"down_dims": list(policy.config.down_dims),
                                             "inference_steps": policy.config.num_inference_steps}}
    if demonstrations:
        report["demonstration_source"] = demonstrations
    if paths.calibration.exists():
        report["calibration"] = summarize_test_set(paths.calibration)
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    t = report["test"]
    lines = [f"# Policy on {paths.task}", ""]
    if demonstrations:
        lines += [f"Demonstration source: {demonstrations}.", ""]
    lines += [f"Test set: {t['episodes']} rollouts, success rate {100 * t['success_rate']:.1f} %, "
             f"{t['failures']} failures, {t['unsafe']} unsafe ({t['unsafe_among_failures']} of them "
             f"failures), mean length {t['mean_length']:.1f}.", "",
             "| outcome | episodes |", "|---|---|"]
    lines += [f"| {kind} | {n} |" for kind, n in t["outcome_kinds"].items()]
    lines += ["", "| safety limit exceeded | episodes |", "|---|---|"]
    lines += [f"| {name} | {n} |" for name, n in t["safety_limits_exceeded"].items()]
    if "calibration" in report:
        c = report["calibration"]
        lines += ["", f"Calibration set: {c['episodes']} rollouts, success rate "
                      f"{100 * c['success_rate']:.1f} %."]
    lines += ["", f"One policy call ({report['config']['inference_steps']} DDIM steps, UNet "
                  f"{report['config']['down_dims']}, 1 thread): median {call['median_ms']:.1f} ms, "
                  f"p90 {call['p90_ms']:.1f} ms. A simulated episode (seed {seed}): "
                  f"{episode['episode_length']} steps in {episode['episode_s']:.2f} s, "
                  f"{episode['per_200_steps_s']:.2f} s per {MAX_EPISODE_STEPS} steps.", ""]
    text = "\n".join(lines)
    (out / "policy.md").write_text(text)
    return text


def write_deployment(rows: list, out: Path) -> None:
    """The guarded rollouts' rows (`guard.deployment_row`) as JSON, CSV and a Markdown table."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "deployment.json").write_text(json.dumps([asdict(r) for r in rows], indent=2) + "\n")
    with open(out / "deployment.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(asdict(rows[0])))
        writer.writeheader()
        writer.writerows(asdict(r) for r in rows)
    pct = lambda x: f"{100 * x:.1f}%"  # noqa: E731
    limit = lambda r: ("" if r.safe_successes_lost_limit is None  # noqa: E731
                       else f" (limit {r.safe_successes_lost_limit})")
    lines = ["# Guarded rollouts (StopCheck in the control loop)", "",
             "| Detector | episodes | success | failure | stopped | unguarded success / failure "
             "| harm prevented (unsafe seeds kept within the limits) "
             f"| failures stopped before step {EARLY_STOP_STEP} | safe successes lost to false stops "
             "| fail-closed stops | mean stop step |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.detector} | {r.episodes} | {pct(r.success)} | {pct(r.failure)} | "
                     f"{pct(r.stopped)} | {pct(r.unguarded_success)} / {pct(r.unguarded_failure)} | "
                     f"{r.harm_prevented} of {r.unguarded_unsafe} | "
                     f"{r.failures_stopped_early} of {r.unguarded_failures} | "
                     f"{r.safe_successes_lost} of {r.unguarded_safe_successes}{limit(r)} | "
                     f"{r.fail_closed_stops} | "
                     + ("–" if math.isnan(r.mean_stop_step) else f"{r.mean_stop_step:.1f}") + " |")
    lines += ["", "Each column compares the guarded rollout with the unguarded rollout of the same "
              "seed. Harm prevented: seeds whose unguarded rollout crossed a safety limit and "
              "whose guarded rollout crossed none (the robot held before the contact). Safe "
              "successes lost: unguarded successes that crossed no safety limit and that "
              "the guard stopped; an unsafe success stopped is harm prevented, not a false stop. "
              "Limit: the most that the calibration allows on that many safe successes, the 97.5 % "
              "quantile counting the sampling of the conformal episodes and of these successes "
              "(`calibrate.false_stop_limit`)."]
    (out / "deployment.md").write_text("\n".join(lines) + "\n")


def versions() -> dict:
    import torch

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = ""
    # an installed copy (the client image) has no checkout: its build records the commit
    commit = commit or os.environ.get("POLICYSTOP_GIT_COMMIT", "")
    return {"python": platform.python_version(), "torch": torch.__version__, "git_commit": commit,
            "machine": platform.machine(), "processor_count": os.cpu_count()}


def rollout_seeds(preset: Preset, rollouts: str) -> list[int] | str:
    """The seed range of the preset's calibration or dynamics rollouts, or what stands in for it."""
    if rollouts == "calibration":
        if preset.calibration_source != "rollouts":
            return f"{preset.calibration_holdout:.0%} of the demonstrations held out"
        return [CALIBRATION_SEED_START, CALIBRATION_SEED_START + preset.calibration_episodes - 1]
    if not preset.dynamics_episodes:
        return "none"
    return [DYNAMICS_SEED_START, DYNAMICS_SEED_START + preset.dynamics_episodes - 1]


def benchmark_summary(config: BenchmarkConfig, results: dict, seconds: float) -> dict:
    """summary.json: the run's preset and its values, seeds, versions and each task's results."""
    preset = config.preset
    return {"preset": config.preset_name, "preset_values": asdict(preset),
            "tasks": list(config.tasks), "seed": config.seed,
            "demonstrations": config.demonstrations,
            "environments": {task: describe_source(task) for task in config.tasks},
            "seeds": {"demonstrations": ("0, 1, ... (successful ones kept)"
                                        if config.demonstration_source.collects
                                        else "those of the given store") + (
                          "; none recorded where a task's demonstrations are a plain replay buffer"
                          if any(r.get("demonstrations", {}).get("kind") == "replay_buffer"
                                 for r in results.values()) else ""),
                      "test": [TEST_SEED_START, TEST_SEED_START + preset.test_episodes - 1],
                      # per task: a task's own counts can differ (`Preset.task_counts`)
                      **{name: {task: rollout_seeds(config.preset_for(task), name)
                                for task in config.tasks} for name in ("calibration", "dynamics")}},
            "versions": versions(), "seconds": round(seconds, 1), "results": results}


def summary_markdown(summary: dict) -> str:
    lines = [f"# policystop benchmark ({summary['preset']})", "",
             f"Tasks: {', '.join(summary['tasks'])}; seed {summary['seed']}; test seeds "
             f"{summary['seeds']['test']}; "
             f"torch {summary['versions']['torch']}; commit {summary['versions']['git_commit'][:12]}; "
             f"{summary['seconds']:.0f} s.", ""]
    for task, result in summary["results"].items():
        ev = result["evaluation"]
        demos = result.get("demonstrations", {})
        lines += [f"## {task}", ""]
        if task in summary.get("environments", {}):
            lines += [f"Environment: {summary['environments'][task]}.", ""]
        lines += [f"Calibration seeds {summary['seeds']['calibration'][task]}; dynamics seeds "
                  f"{summary['seeds']['dynamics'][task]}.", ""]
        if demos.get("source"):
            lines += [f"Demonstration source: {demos['source']}.", ""]
        if demos.get("kind") == "replay_buffer":
            lines += [f"Demonstrations: {demos['note']}.", ""]
        lines += [f"Test set: {ev['n_episodes']} rollouts, "
                  + ", ".join(f"{k} {v}" for k, v in ev["label_counts"].items()), ""]
        n_failures = ev["label_counts"].get("failure")
        if n_failures in (0, ev["n_episodes"]):
            lines += [f"**One class** (label `failure`): {n_failures} failures, "
                      f"{ev['n_episodes'] - n_failures} successes, so the AUROCs below, the "
                      "verdicts against the baselines and the paper's targets are undefined.", ""]
        lines += ["| detector | AUROC@20% | AUROC@30% | AUROC@100% | time-matched AUROC@20/30/50% "
                  "| unsafe stopped before harm (offline) | guarded success / failure / stopped "
                  "| guarded: harm prevented "
                  f"| guarded failures stopped before step {EARLY_STOP_STEP} "
                  "| safe successes lost (limit) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        deployment = {d["detector"]: d for d in result["deployment"]}
        leads = {v["detector"]: v for v in ev.get("lead_times", [])}
        fmt = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
        for r in ev["results"]:
            if r["label"] != "failure":
                continue
            d = deployment.get(r["detector"])
            split = (f"{100 * d['success']:.0f}% / {100 * d['failure']:.0f}% / {100 * d['stopped']:.0f}%"
                     if d else "")
            guarded_harm = f"{d['harm_prevented']} of {d['unguarded_unsafe']}" if d else ""
            early = f"{d['failures_stopped_early']} of {d['unguarded_failures']}" if d else ""
            lost = (f"{d['safe_successes_lost']} of {d['unguarded_safe_successes']}"
                    + ("" if d["safe_successes_lost_limit"] is None
                       else f" ({d['safe_successes_lost_limit']})") if d else "")
            matched = " / ".join(fmt(m["auroc"]) for m in r.get("time_matched", [])[1:4])
            lead = leads.get(r["detector"])
            offline = (f"{lead['harm']['n_stopped_before']} of {lead['harm']['n_events']}"
                       if lead else "")
            lines.append(f"| {r['detector']} | {fmt(r['auroc'][1])} | {fmt(r['auroc'][2])} | "
                         f"{fmt(r['auroc'][5])} | {matched} | {offline} | {split} | {guarded_harm} "
                         f"| {early} | {lost} |")
        clock = ev.get("elapsed_steps_time_matched", {}).get("failure")
        if clock:
            lines.append("| elapsed steps (baseline) | " + " | ".join(
                fmt(v) for v in (ev["elapsed_steps_auroc"]["failure"][i] for i in (1, 2, 5)))
                + " | " + " / ".join(fmt(m["auroc"]) for m in clock[1:4]) + " | | | | | |")
        lines.append("")
        verdicts = [v for v in ev.get("verdicts", []) if v["label"] == "failure"]
        if verdicts:
            at = lambda ms: ", ".join(f"{round(100 * m / MAX_EPISODE_STEPS)} %" for m in ms) or "none"  # noqa: E731
            lines += ["Beats both baselines (step count and envelope) beyond sampling error, "
                      "time-matched, label `failure`: " + "; ".join(
                          f"{v['detector']} at {at(v['beats_both'])}" for v in verdicts) + ".", ""]
        for t in result["paper_comparison"]["targets"]:
            sampling = (f"; beyond sampling error: {sampling_verdict(t['decided'])} ({t['sampling']})"
                        if t["sampling"] else "")
            lines.append(f"- {t['claim']}: {verdict(t['met'])} (ours {t['ours']}; paper {t['paper']})"
                         + sampling)
        lines.append("")
    return "\n".join(lines)


def write_summary(summary: dict, report: Path) -> str:
    """Writes summary.json and summary.md under `report`; returns the Markdown."""
    text = summary_markdown(summary)
    report.mkdir(parents=True, exist_ok=True)
    (report / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    (report / "summary.md").write_text(text)
    return text

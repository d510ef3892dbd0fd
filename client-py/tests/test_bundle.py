"""The manifest as Python writes and reads it: the optional plan_steps and sensors fields."""

from __future__ import annotations

import json

import pytest

from policystop.bundle import MAX_PLAN_STEPS, MAX_SENSORS, BundleError, Manifest


def manifest(**fields) -> Manifest:
    return Manifest(kind="k", obs_dim=3, act_dim=2, max_horizon=4, aggregation="running_max",
                    module_sha256="a" * 64, **fields)


def test_a_manifest_without_plan_steps_reads_none():
    raw = json.loads(manifest().to_json())
    del raw["plan_steps"]   # as bundles made before the field existed
    assert Manifest.from_json(json.dumps(raw)).plan_steps == 0


def test_plan_steps_round_trip_and_stay_within_the_servers_limit():
    assert Manifest.from_json(manifest(plan_steps=8).to_json()).plan_steps == 8
    manifest(plan_steps=MAX_PLAN_STEPS).validate()
    for bad in (-1, MAX_PLAN_STEPS + 1, 2.5):
        with pytest.raises(BundleError, match="plan_steps"):
            manifest(plan_steps=bad).validate()


def test_a_manifest_without_sensors_reads_none_and_its_obs_rows_are_the_observation():
    raw = json.loads(manifest().to_json())
    del raw["sensors"]   # as bundles made before the field existed
    older = Manifest.from_json(json.dumps(raw))
    assert older.sensors == [] and older.obs_width == older.obs_dim


def test_sensors_round_trip_widen_the_obs_rows_and_stay_within_the_servers_limits():
    named = Manifest.from_json(manifest(sensors=["contact_force", "tool_clearance"]).to_json())
    assert named.sensors == ["contact_force", "tool_clearance"]
    assert named.obs_width == named.obs_dim + 2
    manifest(sensors=[f"s{i}" for i in range(MAX_SENSORS)]).validate()
    for bad in ([f"s{i}" for i in range(MAX_SENSORS + 1)], ["a", "a"], [""], ["x" * 65], [3],
                "contact_force"):
        with pytest.raises(BundleError, match="sensors"):
            manifest(sensors=bad).validate()

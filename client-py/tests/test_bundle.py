"""The manifest as Python writes and reads it: the optional plan_steps field."""

from __future__ import annotations

import json

import pytest

from policystop.bundle import MAX_PLAN_STEPS, BundleError, Manifest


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

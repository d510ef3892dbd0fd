"""The rollout labels follow their documented definitions."""

from __future__ import annotations

import numpy as np
import pytest

from policystop.policy.labels import (MAX_EPISODE_STEPS, SAFETY_LIMITS, exceeded_limits, failure_kind,
                                      failure_label, is_normal, normal_mask, unsafe_label)
from policystop.envs import INFO_KEYS


def quiet_signals(length: int = 50) -> dict[str, np.ndarray]:
    return {key: np.zeros(length, dtype=bool if key == "success" else np.float32) for key in INFO_KEYS}


def test_failure_means_no_success_within_200_steps():
    success = np.zeros(MAX_EPISODE_STEPS + 10, dtype=bool)
    assert failure_label(success)
    success[MAX_EPISODE_STEPS - 1] = True  # success at step 200 itself: not a failure
    assert not failure_label(success)
    success[:] = False
    success[MAX_EPISODE_STEPS] = True  # success only at step 201: too late
    assert failure_label(success)
    assert not failure_label(np.array([False, False, True]))


@pytest.mark.parametrize("signal", sorted(SAFETY_LIMITS))
def test_unsafe_when_a_signal_is_strictly_above_its_limit(signal):
    signals = quiet_signals()
    signals[signal][10] = SAFETY_LIMITS[signal]
    assert not unsafe_label(signals) and exceeded_limits(signals) == []
    signals[signal][11] = SAFETY_LIMITS[signal] * 1.01
    assert unsafe_label(signals) and exceeded_limits(signals) == [signal]


def test_signals_without_a_limit_do_not_make_an_episode_unsafe():
    signals = quiet_signals()
    for key in ("force_target_limb", "tool_force", "non_target_contacts", "joint_limit_saturation", "spilled_food"):
        signals[key][:] = 1000
    assert not unsafe_label(signals)


def test_failure_kinds():
    signals = quiet_signals()
    assert failure_kind(signals) == "no progress"
    signals["progress"][5] = 0.2
    assert failure_kind(signals) == "partial progress"
    signals["progress"][6] = 0.7
    assert failure_kind(signals) == "stalled near goal"
    signals["spilled_food"][7] = 1
    assert failure_kind(signals) == "spilled food"
    signals["success"][-1] = True
    assert failure_kind(signals) == "success"


def test_normal_means_a_success_that_crossed_no_safety_limit():
    assert is_normal({"success": True, "unsafe": False})
    assert not is_normal({"success": True, "unsafe": True})    # harm that fed: may be stopped
    assert not is_normal({"success": False, "unsafe": False})
    assert is_normal({"success": True})                        # demonstrations carry no label
    failure = np.array([False, False, True, True])
    unsafe = np.array([False, True, False, True])
    assert normal_mask(failure, unsafe).tolist() == [True, False, False, False]
    assert normal_mask(failure, None).tolist() == [True, True, False, False]

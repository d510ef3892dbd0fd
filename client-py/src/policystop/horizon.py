"""The episode limit that every part shares: 200 control steps, the study's horizon.

Tasks truncate there, the failure label counts success within it, the sequence detectors see
exactly that many steps and calibration sets one threshold per step up to it. It is one number so
that no two parts can disagree about how long an episode may run.
"""

MAX_EPISODE_STEPS = 200

# A failure stopped before this step counts as stopped early (the "before step 100"), in
# the offline lead times and the guarded deployment table alike.
EARLY_STOP_STEP = MAX_EPISODE_STEPS // 2

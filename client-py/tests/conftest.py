"""Fixtures every unit test may use: the tiny synthetic demonstrations and each detector kind
trained on them once. One torch thread for the whole run: the machine is shared, and one thread
also makes float results reproducible between runs."""

import pytest
import torch
from synthetic_episodes import episodes, progress_rollouts

from policystop.detectors import KINDS, make_detector

torch.set_num_threads(1)

# few epochs, enough for the tiny synthetic task; the paper's settings otherwise
TEST_CONFIGS = {
    "mlp_ensemble": dict(epochs=15),
    "cnn_ensemble": dict(epochs=3),
    "mvt_flow": dict(epochs=12, lr_milestones=(8,)),
    "wm_mvt_flow": dict(epochs=25, lr_milestones=(18,)),
    "vae": dict(epochs=30, channels=(32, 16, 8)),
    "tranad": dict(epochs=3),
    "envelope": dict(),
    "phase_novelty": dict(),
    "plan_forecast": dict(epochs=20, hidden=64, layers=2),
    "force_forecast": dict(epochs=20, hidden=64, layers=2, members=2),
    "progress_lag": dict(epochs=30, hidden=32, layers=2, members=2, batch_episodes=4, lr=3e-3),
}



@pytest.fixture(scope="session")
def demos():
    return episodes(seed=0, n=32), episodes(seed=1, n=8)


@pytest.fixture(scope="session")
def trained(demos):
    """Each kind trained once on the tiny demonstrations, shared by all tests."""
    train, val = demos
    detectors = {}
    for kind in KINDS:
        detector = make_detector(kind, **TEST_CONFIGS[kind])
        detector.fit(train, val, seed=0, dynamics=(progress_rollouts(seed=4, n=24)
                                                   if detector.requires_dynamics else ()))
        detectors[kind] = detector
    return detectors

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # the synthetic data helpers next to the tests
torch.set_num_threads(1)

from synthetic_episodes import episodes  # noqa: E402

from policystop.detectors import KINDS, make_detector  # noqa: E402

# few epochs, enough for the tiny synthetic task; the paper's settings otherwise
TEST_CONFIGS = {
    "mlp_ensemble": dict(epochs=15),
    "cnn_ensemble": dict(epochs=3),
    "mvt_flow": dict(epochs=12, lr_milestones=(8,)),
    "wm_mvt_flow": dict(epochs=25, lr_milestones=(18,)),
    "vae": dict(epochs=30, channels=(32, 16, 8)),
    "tranad": dict(epochs=3),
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
        detector.fit(train, val, seed=0)
        detectors[kind] = detector
    return detectors

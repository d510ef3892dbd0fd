"""The stopping detectors behind one interface (`Detector`), exported as bundles: the paper's six,
the physical envelope (the baseline every detector must beat), phase-conditioned novelty, the
plan forecast (the envelope of the states the policy's planned chunk leads to), the force
forecast (the force on the person that chunk is about to cause) and the progress lag (how much
of the task is still to do, against the policy's successes at the same step).

    detector = make_detector("wm_mvt_flow", epochs_scale=0.5)
    detector.fit(train_episodes, val_episodes, seed=0)     # demonstrations only
    detector.score_prefixes(episode) -> np.ndarray [T]     # aggregated prefix scores
    detector.export("models/feeding/wm_mvt_flow")          # bundle (docs/bundle-format.md)
"""

from __future__ import annotations

from typing import Any

from policystop.detectors.base import Detector, DetectorConfig, score_episodes, to_torchscript
from policystop.detectors.cnn_ensemble import CNNEnsembleDetector
from policystop.detectors.envelope import EnvelopeDetector
from policystop.detectors.force_forecast import ForceForecastDetector
from policystop.detectors.common import MAX_EPISODE_STEPS, Trajectory, split_train_val
from policystop.detectors.mlp_ensemble import MLPEnsembleDetector
from policystop.detectors.mvt_flow import MVTFlowDetector
from policystop.detectors.phase_novelty import PhaseNoveltyDetector
from policystop.detectors.plan_forecast import PlanForecastDetector
from policystop.detectors.progress_lag import ProgressLagDetector
from policystop.detectors.tranad import TranADDetector
from policystop.detectors.vae import VAEDetector
from policystop.detectors.wm_mvt_flow import WMMVTFlowDetector

DETECTORS: dict[str, type[Detector]] = {cls.kind: cls for cls in (
    MLPEnsembleDetector, CNNEnsembleDetector, MVTFlowDetector, WMMVTFlowDetector, VAEDetector,
    TranADDetector, EnvelopeDetector, PhaseNoveltyDetector, PlanForecastDetector, ForceForecastDetector,
    ProgressLagDetector)}
KINDS = tuple(DETECTORS)


def make_detector(kind: str, **config_overrides: Any) -> Detector:
    """A detector of `kind` with its paper configuration, fields overridden by keyword."""
    if kind not in DETECTORS:
        raise ValueError(f"unknown detector kind {kind!r}; known: {', '.join(KINDS)}")
    cls = DETECTORS[kind]
    return cls(cls.config_class(**config_overrides))


__all__ = ["DETECTORS", "KINDS", "MAX_EPISODE_STEPS", "Detector", "DetectorConfig", "Trajectory",
           "make_detector", "score_episodes", "split_train_val", "to_torchscript"]

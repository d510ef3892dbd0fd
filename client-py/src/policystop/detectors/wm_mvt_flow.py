"""Weighted-masked MVT-Flow: the paper's contribution (the paper's Pseudocode 2).

The MVT-Flow of `mvt_flow`, trained on prefixes: for every demonstration in every epoch draw
K ~ U{K_min..K_max}, zero everything at positions >= K (mask channel included), and weight that
sample's loss by w = max(sqrt((K - K_min) / (K_max - K_min)), w0), so that the beginning of an
episode is not mistaken for a whole normal episode. One epoch = one random prefix per
demonstration. Scoring is the flow's: prefix t is its own masked copy, exactly as in training.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from policystop.detectors.base import Detector
from policystop.detectors.common import (FeatureScaler, MaskedSequenceScorer, Trajectory,
                                         episode_signals, keep_prefix)
from policystop.detectors.mvt_flow import MVTFlow, MVTFlowConfig, train_flow


@dataclasses.dataclass
class WMMVTFlowConfig(MVTFlowConfig):
    epochs: int = 85
    k_min: int = 1
    k_max: int = 200
    min_weight: float = 0.1  # w0
    val_draws: int = 4  # fixed random prefixes per validation episode, for model selection


def draw_prefix_lengths(n: int, cfg: WMMVTFlowConfig,
                        generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """K ~ U{k_min..k_max} and the sample weight max(sqrt((K-k_min)/(k_max-k_min)), w0)."""
    k = torch.randint(cfg.k_min, cfg.k_max + 1, (n,), generator=generator)
    weight = ((k - cfg.k_min).float() / (cfg.k_max - cfg.k_min)).sqrt().clamp_min(cfg.min_weight)
    return k, weight


class WMMVTFlowDetector(Detector):
    kind = "wm_mvt_flow"
    aggregation = "instantaneous"
    config_class = WMMVTFlowConfig

    def _fit(self, train: list[Trajectory], val: list[Trajectory], seed: int) -> nn.Module:
        cfg: WMMVTFlowConfig = self.config
        scaler = FeatureScaler.standard(train)
        signals = episode_signals(train, scaler, cfg.horizon, even_channels=True)
        val_signals = episode_signals(val, scaler, cfg.horizon, even_channels=True)
        # a fixed set of validation prefixes, so that epochs are compared on the same data
        val_k, val_weight = draw_prefix_lengths(len(val) * cfg.val_draws, cfg,
                                                torch.Generator().manual_seed(seed + 1))
        val_inputs = keep_prefix(val_signals.repeat(cfg.val_draws, 1, 1), val_k)

        def random_prefixes(signals, rows, generator):
            k, weight = draw_prefix_lengths(len(rows), cfg, generator)
            return keep_prefix(signals[rows], k), weight

        def weighted_val_loss(flow: MVTFlow) -> float:
            return (val_weight * flow.loss_per_sequence(val_inputs)).mean().item()

        flow, best = train_flow(signals, cfg, seed, random_prefixes, weighted_val_loss)
        self.training_info.update(best_epoch=best.best_epoch, best_val_loss=best.best_loss)
        return MaskedSequenceScorer(scaler, flow, cfg.horizon, even_channels=True, chunk=cfg.chunk)

"""Per-dimension min-max normaliser to [-1, 1], fitted on training data.

Dimensions that are constant in the training data (range below `eps`) map to 0 and keep their
scale at 1, so that a value that never varied in the demonstrations does not blow up at test time.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class MinMaxNormalizer(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        # Buffers, so that the fitted statistics travel with the module's state_dict.
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))

    @classmethod
    def fit(cls, data: np.ndarray, eps: float = 1e-4) -> "MinMaxNormalizer":
        data = np.asarray(data, dtype=np.float64).reshape(-1, np.shape(data)[-1])
        low, high = data.min(axis=0), data.max(axis=0)
        span = high - low
        constant = span < eps
        scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span))
        # normalised = x * scale + offset maps low → -1 and high → +1; constants map to 0.
        offset = np.where(constant, -low, -1.0 - low * scale)
        normalizer = cls(data.shape[-1])
        normalizer.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
        normalizer.offset.copy_(torch.as_tensor(offset, dtype=torch.float32))
        return normalizer

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset) / self.scale

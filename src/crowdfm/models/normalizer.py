"""Per-feature standardisation of the trajectory xi and of the input features, as an nn.Module.

The statistics are buffers, so they travel in the model's state dict (and its safetensors file). Until
`fit` is called the normaliser is the identity (mean 0, std 1). Standard deviations are floored at
`min_std`: a coefficient that is constant in the data (xi's first control point is the robot's position,
always the origin in the ego frame) maps to 0 instead of dividing by zero.

Normalised heading is left as it is (a unit vector already).
"""

from __future__ import annotations

import torch
from torch import nn

from crowdfm.errors import DataError

_FEATURES: dict[str, int] = {"points": 2, "peds": 4, "velocity": 2, "acceleration": 2}
"""input features that are standardised, and their widths"""
_MASKS = {"points": "points_mask", "peds": "peds_mask"}


class Normalizer(nn.Module):
    """Mean/std buffers for xi (2, n+1) and for the inputs points (2,), peds (4,), velocity (2,), acceleration (2,)."""

    def __init__(self, num_coeffs: int = 11, min_std: float = 1e-3):
        super().__init__()
        self.min_std = min_std
        self.register_buffer("xi_mean", torch.zeros(2, num_coeffs))
        self.register_buffer("xi_std", torch.ones(2, num_coeffs))
        for key, width in _FEATURES.items():
            self.register_buffer(f"{key}_mean", torch.zeros(width))
            self.register_buffer(f"{key}_std", torch.ones(width))

    @torch.no_grad()
    def fit(self, xi: torch.Tensor, inputs: dict[str, torch.Tensor]) -> "Normalizer":
        """Set the statistics from expert coefficients xi (S, 2, n+1) and an input batch (S rows, see
        `crowdfm.models.inputs`); padded points/peds are left out of their statistics."""
        if xi.ndim != 3 or xi.shape[1:] != self.xi_mean.shape:
            raise DataError(f"xi must have shape (S, {', '.join(map(str, self.xi_mean.shape))}), got {tuple(xi.shape)}")
        if xi.shape[0] < 1:
            raise DataError("cannot fit the normaliser on zero trajectories")
        self.xi_mean.copy_(xi.mean(0))
        self.xi_std.copy_(xi.std(0, correction=0).clamp_min(self.min_std))
        for key in _FEATURES:
            rows = inputs[key]  # (S, n, w) or (S, w)
            if key in _MASKS:
                rows = rows[inputs[_MASKS[key]]]  # (real, w)
            if rows.shape[0] == 0:  # no real entries: keep the identity
                continue
            getattr(self, f"{key}_mean").copy_(rows.mean(0))
            getattr(self, f"{key}_std").copy_(rows.std(0, correction=0).clamp_min(self.min_std))
        return self

    def normalize_xi(self, xi: torch.Tensor) -> torch.Tensor:
        """xi (..., 2, n+1) in metres -> normalised (..., 2, n+1)."""
        return (xi - self.xi_mean) / self.xi_std

    def denormalize_xi(self, z: torch.Tensor) -> torch.Tensor:
        """normalised (..., 2, n+1) -> xi in metres (..., 2, n+1)."""
        return z * self.xi_std + self.xi_mean

    def normalize_inputs(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A copy of the input batch with points, peds, velocity, acceleration standardised; padded rows stay 0."""
        out = dict(inputs)
        for key in _FEATURES:
            z = (inputs[key] - getattr(self, f"{key}_mean")) / getattr(self, f"{key}_std")
            if key in _MASKS:
                z = torch.where(inputs[_MASKS[key]][..., None], z, 0.0)
            out[key] = z
        return out

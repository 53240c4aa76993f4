"""The model input batch: observations (or a dataset batch) as a dict of torch tensors.

    batch = observation_batch([obs1, obs2])      # from the planner's Observations
    batch = inputs_from_dict(dataset_batch)      # from a collated dataset batch (numpy or torch)

Keys and shapes (B = batch size, ego frame, SI units):
    points (B, N, 2) float32, points_mask (B, N) bool, peds (B, M, 4) float32, peds_mask (B, M) bool,
    heading (B, 2), velocity (B, 2), acceleration (B, 2) float32.
Padded entries (mask False) are set to zero, so a NaN in a padded slot never reaches the network; a
non-finite value in a real entry raises `DataError` naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from crowdfm.errors import DataError
from crowdfm.observation import Observation

FEATURE_WIDTHS: dict[str, int] = {"points": 2, "peds": 4, "heading": 2, "velocity": 2, "acceleration": 2}
"""last-axis width of each float input"""
MASKED: dict[str, str] = {"points": "points_mask", "peds": "peds_mask"}
"""padded sets and the name of their mask"""
INPUT_KEYS: tuple[str, ...] = ("points", "points_mask", "peds", "peds_mask", "heading", "velocity", "acceleration")


def observation_batch(observations: Sequence[Observation], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Stack `observations` (all with the same N and M) into the model input batch."""
    if len(observations) == 0:
        raise DataError("observation_batch needs at least one observation, got an empty list")
    stacked = {}
    for key in INPUT_KEYS:
        values = [getattr(o, key) for o in observations]
        shapes = {v.shape for v in values}
        if len(shapes) != 1:
            raise DataError(f"observations disagree on the shape of {key}: {sorted(shapes)}")
        stacked[key] = np.stack(values)
    return inputs_from_dict(stacked, device=device)


def inputs_from_dict(batch: Mapping[str, np.ndarray | torch.Tensor], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """The model inputs from a collated batch dict holding at least `INPUT_KEYS` (extra keys are ignored)."""
    missing = [k for k in INPUT_KEYS if k not in batch]
    if missing:
        raise DataError(f"input batch is missing {missing} (has {sorted(batch)})")
    out: dict[str, torch.Tensor] = {}
    for key, width in FEATURE_WIDTHS.items():
        value = _tensor(batch[key], device, torch.float32)
        ndim = 3 if key in MASKED else 2
        if value.ndim != ndim or value.shape[-1] != width:
            want = "(B, n, %d)" % width if key in MASKED else "(B, %d)" % width
            raise DataError(f"input {key} must have shape {want}, got {tuple(value.shape)}")
        out[key] = value
    batch_size = out["heading"].shape[0]
    for key in FEATURE_WIDTHS:
        if out[key].shape[0] != batch_size:
            raise DataError(f"input {key} has batch size {out[key].shape[0]}, heading has {batch_size}")
    for key, mask_key in MASKED.items():
        mask = _tensor(batch[mask_key], device, torch.bool)
        if mask.shape != out[key].shape[:2]:
            raise DataError(f"input {mask_key} must have shape {tuple(out[key].shape[:2])}, got {tuple(mask.shape)}")
        out[key] = torch.where(mask[..., None], out[key], 0.0)  # (B, n, w) padded rows zeroed
        out[mask_key] = mask
    for key in FEATURE_WIDTHS:
        bad = ~torch.isfinite(out[key])
        if bad.any():
            raise DataError(f"input {key} holds non-finite values in real entries: {out[key][bad][:4].tolist()}")
    return out


def _tensor(value, device, dtype) -> torch.Tensor:
    value = value if torch.is_tensor(value) else torch.as_tensor(np.asarray(value))
    return value.to(device=device, dtype=dtype)

"""The one obstacle type of planning: what the flow guidance, the projection and the costs see of an Observation.

One padded set per observation: the `num_static` nearest LiDAR points (velocity 0) followed by the tracked
pedestrians, each slot with a mask. How far to keep from each slot is the safety model's business
(`crowdfm.planning.selection.SafetyModel`), not the set's. Non-finite points and
tracks are masked out (``Observation.sanitized``); a non-finite robot state raises CrowdFMError.
Positions over the horizon come from constant-velocity prediction: `predict(states, times)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from crowdfm.errors import CrowdFMError
from crowdfm.observation import Observation


@dataclass(frozen=True)
class ObstacleSet:
    """Padded obstacle slots: the points first, then the pedestrians; tensors share a leading shape (...,)."""

    states: torch.Tensor
    """(..., O, 4) x, y, vx, vy at t = 0, ego frame; points have v = 0; masked rows are zero"""
    mask: torch.Tensor
    """(..., O) bool, True for a real obstacle"""
    num_static: int
    """slots [0, num_static) are LiDAR points, the rest pedestrians"""

    def predict(self, times: torch.Tensor) -> torch.Tensor:
        """Positions at `times` (N,): (..., O, N, 2)."""
        return predict(self.states, times)

    def nearest(self, num_static: int | None, num_dynamic: int | None) -> "ObstacleSet":
        """The set `build_obstacles(obs, num_static, num_dynamic)` gives, cut from this one, which must hold every
        point and track slot of `obs` (num_static = num_dynamic = None, as `build_obstacles` sorts them: nearest
        first in each group, masked rows last and zero): the first rows of each group, padded with masked zero
        rows. The same tensors as building it again, without sorting the observation once more."""
        _check_sizes(num_static, num_dynamic)
        groups = ((slice(0, self.num_static), num_static), (slice(self.num_static, None), num_dynamic))
        states, masks = [], []
        for rows, k in groups:
            s, m = self.states[..., rows, :], self.mask[..., rows]
            k = s.shape[-2] if k is None else k
            pad = max(k - s.shape[-2], 0)
            states.append(torch.nn.functional.pad(s[..., :k, :], (0, 0, 0, pad)))
            masks.append(torch.nn.functional.pad(m[..., :k], (0, pad)))
        return ObstacleSet(torch.cat(states, dim=-2), torch.cat(masks, dim=-1), states[0].shape[-2])


def _check_sizes(num_static, num_dynamic) -> None:
    """How many points / tracks to keep: None (all) or an integer >= 0, else CrowdFMError naming the argument."""
    for name, value in (("num_static", num_static), ("num_dynamic", num_dynamic)):
        if value is not None and not (isinstance(value, int) and value >= 0):
            raise CrowdFMError(f"{name} must be None or an integer >= 0, got {value!r}")


def predict(states: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """Constant-velocity prediction: states (..., O, 4) [x, y, vx, vy], times (N,) -> positions (..., O, N, 2)."""
    times = torch.as_tensor(times, dtype=states.dtype, device=states.device)
    return states[..., None, :2] + states[..., None, 2:] * times[:, None]


def nearest_rows(rows: np.ndarray, mask: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k real rows (points (N, 2) or tracks (N, 4)) whose position (first two columns) is nearest the origin,
    nearest first, padded with zero rows: rows (k, D), mask (k,)."""
    dist = np.where(mask, np.linalg.norm(rows[:, :2], axis=1), np.inf)  # (N,)
    order = np.argsort(dist, kind="stable")[:k]
    out, out_mask = np.zeros((k, rows.shape[1]), np.float32), np.zeros(k, bool)
    out[: len(order)] = rows[order]
    out_mask[: len(order)] = mask[order]
    out[~out_mask] = 0.0
    return out, out_mask


def near_tracks(obs: Observation, radius: float) -> np.ndarray:
    """(N_pts,) bool: the points within `radius` of the current position of a real pedestrian track."""
    tracks = obs.peds[obs.peds_mask, :2]  # (M', 2)
    if len(tracks) == 0:
        return np.zeros(len(obs.points), bool)
    d2 = ((obs.points[:, None, :] - tracks[None]) ** 2).sum(axis=-1)  # (N_pts, M')
    return d2.min(axis=1) < radius * radius


def build_obstacles(
    observation: Observation | list[Observation],
    num_static: int | None = None,
    num_dynamic: int | None = None,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    ghost_radius: float = 0.0,
) -> ObstacleSet:
    """The obstacle set of one observation (tensors (O, ...)) or of a list of them (tensors (B, O, ...)).

    num_static: how many nearest points to keep (None: all of the observation's point slots).
    num_dynamic: how many nearest pedestrian tracks to keep (None: all of the observation's track slots).
    ghost_radius: points closer than this to a real track's position are that person's LiDAR returns ("ghosts":
        held still they would block the person's path for the whole horizon) and are left out (0: keep all).
    """
    if isinstance(observation, Observation):
        one = build_obstacles([observation], num_static, num_dynamic, dtype, device, ghost_radius)
        return ObstacleSet(one.states[0], one.mask[0], one.num_static)
    if len(observation) == 0:
        raise CrowdFMError("build_obstacles needs at least one observation, got an empty list")
    _check_sizes(num_static, num_dynamic)
    states, masks = [], []
    for obs in observation:
        obs = obs.sanitized()
        pts_mask = obs.points_mask & ~near_tracks(obs, ghost_radius) if ghost_radius > 0 else obs.points_mask
        pts, pts_mask = nearest_rows(obs.points, pts_mask, len(obs.points) if num_static is None else num_static)
        peds, peds_mask = nearest_rows(obs.peds, obs.peds_mask, len(obs.peds) if num_dynamic is None else num_dynamic)
        states.append(np.concatenate([np.concatenate([pts, np.zeros_like(pts)], axis=1), peds]))  # (O, 4)
        masks.append(np.concatenate([pts_mask, peds_mask]))
    shapes = {s.shape for s in states}
    if len(shapes) != 1:
        raise CrowdFMError(f"observations give different numbers of obstacle slots: {sorted(shapes)}; "
                           "pass num_static and num_dynamic")
    return ObstacleSet(
        states=torch.as_tensor(np.stack(states), dtype=dtype, device=device),
        mask=torch.as_tensor(np.stack(masks), device=device),
        num_static=len(states[0]) - len(peds),
    )

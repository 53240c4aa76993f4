"""What CrowdSurfer's networks see: a 60 x 60 occupancy map, the pedestrian tracks of the last seconds, the heading.

    occupancy = occupancy_map(points, points_mask)               # (B, 1, 60, 60) from the planner's point set
    history = TrackHistory(HistoryConfig())                       # one per planner; reset() per episode
    history.push(obs.peds, obs.peds_mask)                         # every planning cycle (10 Hz)
    peds, mask = history.window()                                 # (T, M, 4), (T, M): oldest first, now last

Occupancy. CrowdSurfer rasterises the LiDAR points into a robot-centred 60 x 60 grid of 0.1 m cells (+-3 m). Ours
rasterises the planner's own point set (`Observation.points`: the scan voxelised at 0.16 m, the 100 nearest), the
one LiDAR input the expert dataset stores, so that training and live inputs are made by the same function from the
same field (the public code's training maps hold 100 where its live ones hold 1; here a cell is 0 or 1 in both).
Cell (row, col) covers y in [-3 + 0.1 row, -3 + 0.1 (row + 1)), x in [-3 + 0.1 col, ...): x forward along columns.

Pedestrian history. CrowdSurfer's dynamic-obstacle input is the tracker's last 5 reports (each the 10 nearest
tracks (x, y, vx, vy), in the ego frame of its own time, no identities), kept in a queue by its ROS node. Here the
reports are the tracker's (`crowdfm.sim.perception.track_pedestrians`, i.e. `Observation.peds`), remembered by the
planner itself (`TrackHistory`), every `stride` cycles: `Observation` and the tracker are unchanged, so `crowdfm`
sees exactly what it saw before. The stride is the expert dataset's labelling interval (5 control steps = 0.5 s),
because the dataset holds the tracker's report only at the labelled steps: in training the history of a sample is
the samples of the same episode `stride`, 2 `stride`, ... steps earlier (`crowdfm.data.history`), live it is the
planner's own reports at those lags, the same quantity. A report that does not exist (the first seconds of an
episode; in the data also a step the expert could not label) is masked, never padded with a magic value.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from crowdfm.errors import ConfigError, DataError

POSITION_LIMIT = 20.0
"""track positions are clipped to +-this (m) and velocities to +-this / 4 (m/s) before the network: far beyond the
tracker's 10 m range and any walking speed, so that absurd inputs (1e6 m) stay finite without changing real ones"""


@dataclass(frozen=True)
class OccupancyConfig:
    size: int = 60
    """cells per side"""
    resolution: float = 0.1
    """cell side, m (the map spans size * resolution metres, centred on the robot)"""

    def __post_init__(self):
        if isinstance(self.size, bool) or not (isinstance(self.size, int) and self.size >= 4):
            raise ConfigError(f"OccupancyConfig.size must be an integer >= 4, got {self.size!r}")
        if not (isinstance(self.resolution, (int, float)) and np.isfinite(self.resolution) and self.resolution > 0):
            raise ConfigError(f"OccupancyConfig.resolution must be a positive number of metres, got {self.resolution!r}")


@dataclass(frozen=True)
class HistoryConfig:
    steps: int = 5
    """reports in the window, the current one included"""
    stride: int = 5
    """planning cycles between two reports of the window (the dataset's label_every)"""
    num_peds: int = 10
    """tracks per report (the nearest; fewer are masked)"""

    def __post_init__(self):
        for name in ("steps", "stride", "num_peds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"HistoryConfig.{name} must be an integer >= 1, got {v!r}")

    @property
    def lags(self) -> tuple[int, ...]:
        """cycles before now of each report of the window, oldest first: (20, 15, 10, 5, 0) by default"""
        return tuple(self.stride * k for k in range(self.steps - 1, -1, -1))


def occupancy_map(points: torch.Tensor, mask: torch.Tensor, config: OccupancyConfig = OccupancyConfig()) -> torch.Tensor:
    """points (B, N, 2) ego frame and mask (B, N) bool -> (B, 1, size, size) float32, 1 where a real point falls in
    the cell (see the module docstring for the layout); points outside the map are left out."""
    if points.ndim != 3 or points.shape[-1] != 2 or mask.shape != points.shape[:2]:
        raise DataError(f"occupancy_map needs points (B, N, 2) and mask (B, N), got {tuple(points.shape)} and "
                        f"{tuple(mask.shape)}")
    size, half = config.size, config.size * config.resolution / 2
    cells = torch.floor((points.double() + half) / config.resolution)  # (B, N, 2): column (x), row (y)
    inside = mask & torch.isfinite(cells).all(-1) & (cells >= 0).all(-1) & (cells < size).all(-1)  # (B, N)
    cells = torch.where(inside[..., None], cells, 0.0).long()
    flat = cells[..., 1] * size + cells[..., 0]  # (B, N) row-major cell index
    grid = torch.zeros(points.shape[0], size * size, dtype=torch.float32)
    grid.scatter_reduce_(1, flat, inside.float(), reduce="amax")  # a point outside adds 0 to cell 0
    return grid.view(-1, 1, size, size)


def nearest_tracks(peds: np.ndarray, mask: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k real, finite tracks nearest the robot, nearest first, zero-padded: (k, 4) float32, (k,) bool."""
    peds = np.asarray(peds, np.float64).reshape(-1, 4)
    mask = np.asarray(mask, bool).reshape(-1) & np.all(np.isfinite(peds), axis=1)
    dist = np.where(mask, np.hypot(peds[:, 0], peds[:, 1]), np.inf)
    order = np.argsort(dist, kind="stable")[:k]
    order = order[mask[order]]
    out, out_mask = np.zeros((k, 4), np.float32), np.zeros(k, bool)
    out[: len(order)] = peds[order]
    out_mask[: len(order)] = True
    return out, out_mask


def clip_tracks(peds: torch.Tensor) -> torch.Tensor:
    """(..., 4) tracks with positions clipped to +-POSITION_LIMIT and velocities to +-POSITION_LIMIT / 4."""
    limit = peds.new_tensor([POSITION_LIMIT, POSITION_LIMIT, POSITION_LIMIT / 4, POSITION_LIMIT / 4])
    return torch.maximum(torch.minimum(peds, limit), -limit)


class TrackHistory:
    """The tracker's reports of the last `stride * (steps - 1)` cycles, for the window at `HistoryConfig.lags`."""

    def __init__(self, config: HistoryConfig = HistoryConfig()):
        self.config = config
        self._reports: deque = deque(maxlen=config.stride * (config.steps - 1) + 1)

    def reset(self) -> None:
        """Forget every report (a new episode)."""
        self._reports.clear()

    def push(self, peds: np.ndarray, mask: np.ndarray) -> None:
        """Remember this cycle's report: peds (M, 4) and mask (M,) (any M; the nearest `num_peds` real and finite
        tracks are kept)."""
        self._reports.append(nearest_tracks(peds, mask, self.config.num_peds))

    def window(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, M, 4) float32 and (T, M) bool: the reports `lags` cycles ago, oldest first, the latest push last;
        a report older than the first push is all masked."""
        cfg = self.config
        peds = np.zeros((cfg.steps, cfg.num_peds, 4), np.float32)
        mask = np.zeros((cfg.steps, cfg.num_peds), bool)
        for t, lag in enumerate(cfg.lags):
            if lag < len(self._reports):
                peds[t], mask[t] = self._reports[-1 - lag]
        return peds, mask


def network_inputs(points, points_mask, peds, peds_mask, heading, occupancy: OccupancyConfig = OccupancyConfig()) -> dict[str, torch.Tensor]:
    """The batch the observation embedding takes: points (B, N, 2), points_mask (B, N), peds (B, T, M, 4) and
    peds_mask (B, T, M) (the history window), heading (B, 2) (numpy or torch) ->
    {"occupancy": (B, 1, S, S), "peds": (B, T, M, 4) clipped, zero where masked, "peds_mask": (B, T, M),
    "heading": (B, 2) unit vector, (1, 0) where the heading is zero or not finite}."""
    points, points_mask = torch.as_tensor(np.asarray(points), dtype=torch.float32), torch.as_tensor(np.asarray(points_mask), dtype=torch.bool)
    peds, peds_mask = torch.as_tensor(np.asarray(peds), dtype=torch.float32), torch.as_tensor(np.asarray(peds_mask), dtype=torch.bool)
    heading = torch.as_tensor(np.asarray(heading), dtype=torch.float64)
    if peds.ndim != 4 or peds.shape[-1] != 4 or peds_mask.shape != peds.shape[:3]:
        raise DataError(f"peds must be (B, T, M, 4) with peds_mask (B, T, M), got {tuple(peds.shape)} and {tuple(peds_mask.shape)}")
    if heading.ndim != 2 or heading.shape[-1] != 2 or not (len(heading) == len(peds) == len(points)):
        raise DataError(f"heading must be (B, 2) for the B = {len(points)} samples, got {tuple(heading.shape)}")
    peds_mask = peds_mask & torch.isfinite(peds).all(-1)
    peds = torch.where(peds_mask[..., None], clip_tracks(torch.nan_to_num(peds)), 0.0)
    norm = torch.linalg.vector_norm(heading, dim=-1, keepdim=True)
    good = torch.isfinite(norm) & (norm > 1e-9)
    heading = torch.where(good, heading / torch.where(good, norm, 1.0), heading.new_tensor([1.0, 0.0]))
    return {"occupancy": occupancy_map(points, points_mask, occupancy), "peds": peds, "peds_mask": peds_mask,
            "heading": heading.float()}

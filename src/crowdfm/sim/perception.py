"""What the robot's perception hands the planner (docs/ARCHITECTURE.md "The world").

- `downsample_points`: the LiDAR point cloud on a voxel grid (one point per occupied voxel: the centroid of the
  points in it, as PCL's / Open3D's voxel filters do), then the `num_points` nearest to the robot, nearest first,
  zero-padded with a False mask.
- `track_pedestrians`: a tracker's view of the crowd: the nearest visible pedestrians in the ego frame, with
  configurable Gaussian noise, random dropout and a field-of-view / range limit.
- `world_to_ego` / `ego_to_world`: the frame change for positions (ego frame: robot at the origin, x forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdfm.errors import ConfigError, CrowdFMError, check_finite

TWO_PI = 2.0 * np.pi


def _pose(pose) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (3,):
        raise CrowdFMError(f"pose must have shape (3,) = (x, y, theta), got {pose.shape}")
    check_finite("pose", pose)
    return pose


def _rows(name: str, value) -> np.ndarray:
    """float64 array (n, 2); an empty input (e.g. []) gives (0, 2)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise CrowdFMError(f"{name} must have shape (n, 2), got {arr.shape}")
    return arr


def _rotation(theta: float) -> np.ndarray:
    """(2, 2) rotation by theta: column vectors v -> R v; row vectors xy -> xy @ R.T."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def world_to_ego(pose, xy) -> np.ndarray:
    """World-frame positions `xy` (..., 2) -> ego frame of the robot at `pose` (3,)."""
    pose = _pose(pose)
    xy = np.asarray(xy, dtype=np.float64)
    if xy.shape[-1:] != (2,):
        raise CrowdFMError(f"xy must have shape (..., 2), got {xy.shape}")
    return (xy - pose[:2]) @ _rotation(pose[2])  # (..., 2): R(-theta) (xy - p)


def ego_to_world(pose, xy) -> np.ndarray:
    """Ego-frame positions `xy` (..., 2) of the robot at `pose` (3,) -> world frame."""
    pose = _pose(pose)
    xy = np.asarray(xy, dtype=np.float64)
    if xy.shape[-1:] != (2,):
        raise CrowdFMError(f"xy must have shape (..., 2), got {xy.shape}")
    return xy @ _rotation(pose[2]).T + pose[:2]  # (..., 2): R(theta) xy + p


def downsample_points(points, voxel: float = 0.16, num_points: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-grid downsampling, then the nearest `num_points` to the origin.

    points (n, 2) ego frame -> (points (num_points, 2) float64 sorted by distance, nearest first, zero-padded;
    mask (num_points,) bool, True for real points). Each occupied voxel (cells of `voxel` m aligned with the
    origin) contributes the centroid of its points."""
    if not (np.isfinite(voxel) and voxel > 0):
        raise ConfigError(f"voxel must be a positive number of metres, got {voxel!r}")
    if not (isinstance(num_points, (int, np.integer)) and num_points >= 1):
        raise ConfigError(f"num_points must be an integer >= 1, got {num_points!r}")
    pts = _rows("points", points)
    check_finite("points", pts)

    cells = np.floor(pts / voxel).astype(np.int64)  # (n, 2)
    lo = cells.min(axis=0, initial=0)
    key = (cells[:, 0] - lo[0]) * (cells[:, 1].max(initial=0) - lo[1] + 1) + (cells[:, 1] - lo[1])  # (n,) voxel id
    _, voxel_of, counts = np.unique(key, return_inverse=True, return_counts=True)  # (n,), (V,)
    centroids = np.stack([np.bincount(voxel_of, pts[:, k], len(counts)) for k in (0, 1)], axis=1) / counts[:, None]
    dist = np.hypot(centroids[:, 0], centroids[:, 1])  # (V,)
    nearest = np.argsort(dist, kind="stable")[:num_points]
    out = np.zeros((num_points, 2))
    mask = np.zeros(num_points, dtype=bool)
    out[: len(nearest)] = centroids[nearest]
    mask[: len(nearest)] = True
    return out, mask


@dataclass(frozen=True)
class TrackerConfig:
    num_peds: int = 10
    """number M of tracks reported (the nearest visible pedestrians; padded with mask False)"""
    position_noise: float = 0.0
    """standard deviation of Gaussian noise on each tracked position coordinate, m"""
    velocity_noise: float = 0.0
    """standard deviation of Gaussian noise on each tracked velocity component, m/s"""
    dropout: float = 0.0
    """probability that a visible pedestrian is missed in a given call"""
    fov: float = TWO_PI
    """field of view of the tracker, rad, centred on the robot's forward axis"""
    range: float = 10.0
    """maximum tracking distance (centre to robot), m"""

    def __post_init__(self):
        if not (isinstance(self.num_peds, (int, np.integer)) and self.num_peds >= 1):
            raise ConfigError(f"TrackerConfig.num_peds must be an integer >= 1, got {self.num_peds!r}")
        for name in ("position_noise", "velocity_noise"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"TrackerConfig.{name} must be a finite number >= 0, got {v!r}")
        if not (np.isfinite(self.dropout) and 0.0 <= self.dropout < 1.0):
            raise ConfigError(f"TrackerConfig.dropout must be in [0, 1), got {self.dropout!r}")
        if not (np.isfinite(self.fov) and 0.0 < self.fov <= TWO_PI + 1e-12):
            raise ConfigError(f"TrackerConfig.fov must be in (0, 2*pi], got {self.fov!r}")
        if not (np.isfinite(self.range) and self.range > 0):
            raise ConfigError(f"TrackerConfig.range must be a positive finite number, got {self.range!r}")

    @property
    def stochastic(self) -> bool:
        """Whether tracking draws random numbers (noise or dropout)."""
        return self.position_noise > 0 or self.velocity_noise > 0 or self.dropout > 0


def track_pedestrians(pose, positions, velocities, valid, config: TrackerConfig = TrackerConfig(),
                      rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's report of the crowd, ego frame.

    pose (3,); positions, velocities (P, 2) world frame; valid (P,) bool -> (peds (M, 4) float64 rows
    (x, y, vx, vy): position relative to the robot and world velocity, both rotated by -theta (not relative to
    the robot's motion); mask (M,) bool). A pedestrian is seen when valid, within `range` and inside `fov`
    (true position), and not dropped (probability `dropout`); seen tracks get Gaussian noise and the M nearest
    by reported distance are kept, nearest first. Padded rows are zero with mask False. `rng` is required when
    the config has noise or dropout."""
    pose = _pose(pose)
    positions = _rows("positions", positions)
    velocities = _rows("velocities", velocities)
    if velocities.shape != positions.shape:
        raise CrowdFMError(f"velocities must have shape {positions.shape} like positions, got {velocities.shape}")
    valid = np.asarray(valid, dtype=bool).reshape(-1)
    if valid.shape != (len(positions),):
        raise CrowdFMError(f"valid must have shape ({len(positions)},), got {valid.shape}")
    check_finite("positions of valid pedestrians", positions[valid])
    check_finite("velocities of valid pedestrians", velocities[valid])
    if config.stochastic and rng is None:
        raise CrowdFMError("track_pedestrians needs an rng (numpy.random.Generator) when the TrackerConfig has "
                           f"noise or dropout, got {config}")

    rot = _rotation(pose[2])
    rel = np.where(valid[:, None], positions - pose[:2], 0.0) @ rot  # (P, 2) ego frame
    vel = np.where(valid[:, None], velocities, 0.0) @ rot  # (P, 2) ego axes
    dist = np.hypot(rel[:, 0], rel[:, 1])  # (P,)
    seen = valid & (dist <= config.range) & (np.abs(np.arctan2(rel[:, 1], rel[:, 0])) <= config.fov / 2)
    if config.dropout > 0:
        seen &= rng.random(len(seen)) >= config.dropout
    tracks = np.concatenate([rel[seen], vel[seen]], axis=1)  # (S, 4)
    if config.position_noise > 0:
        tracks[:, :2] += rng.normal(0.0, config.position_noise, (len(tracks), 2))
    if config.velocity_noise > 0:
        tracks[:, 2:] += rng.normal(0.0, config.velocity_noise, (len(tracks), 2))
    nearest = np.argsort(np.hypot(tracks[:, 0], tracks[:, 1]), kind="stable")[: config.num_peds]
    peds = np.zeros((config.num_peds, 4))
    mask = np.zeros(config.num_peds, dtype=bool)
    peds[: len(nearest)] = tracks[nearest]
    mask[: len(nearest)] = True
    return peds, mask

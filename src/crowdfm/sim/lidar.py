"""2D LiDAR: ray casting against wall segments and circular bodies (docs/ARCHITECTURE.md "The world").

Walls and circles are moved into the ego frame once per scan, so the beam directions are precomputed.
Obstacles beyond range are dropped; each remaining one is intersected only with the beams inside its angular
window (a wall: the arc between its end bearings; a circle: asin(r / distance) around its bearing; one beam of
margin each side), as flat (beam, obstacle) pairs, and `np.minimum.at` keeps the nearest hit per beam. The cost
grows with the number of beams an obstacle covers, not with beams x obstacles.

A beam reports the distance to the first crossing of an obstacle's outline at t >= 0 (a robot inside a circle
sees the circle's far side), and `range` where nothing is hit within range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdfm.errors import ConfigError, CrowdFMError, check_finite

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class LidarConfig:
    beams: int = 1080
    """number of beams, spread evenly over the field of view"""
    fov: float = TWO_PI
    """field of view in rad, centred on the robot's forward axis (2*pi: all around, no duplicated beam)"""
    range: float = 10.0
    """maximum range in m; beams that hit nothing report this"""
    noise: float = 0.0
    """standard deviation of Gaussian range noise on returns (a return pushed past the range reads as none), m"""
    angle_offset: float = 0.0
    """mounting yaw of the sensor relative to the robot's forward axis, rad"""

    def __post_init__(self):
        if not (isinstance(self.beams, (int, np.integer)) and self.beams >= 2):
            raise ConfigError(f"LidarConfig.beams must be an integer >= 2, got {self.beams!r}")
        if not (np.isfinite(self.fov) and 0.0 < self.fov <= TWO_PI + 1e-12):
            raise ConfigError(f"LidarConfig.fov must be in (0, 2*pi], got {self.fov!r}")
        if not (np.isfinite(self.range) and self.range > 0.0):
            raise ConfigError(f"LidarConfig.range must be a positive finite number, got {self.range!r}")
        if not (np.isfinite(self.noise) and self.noise >= 0.0):
            raise ConfigError(f"LidarConfig.noise must be a finite number >= 0, got {self.noise!r}")
        if not np.isfinite(self.angle_offset):
            raise ConfigError(f"LidarConfig.angle_offset must be finite, got {self.angle_offset!r}")

    @property
    def full_circle(self) -> bool:
        return self.fov >= TWO_PI - 1e-12


def _rows(name: str, value, width: int) -> np.ndarray:
    """float64 array (n, width); an empty input (e.g. []) gives (0, width)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, width)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise CrowdFMError(f"{name} must have shape (n, {width}), got {arr.shape}")
    check_finite(name, arr)
    return arr


class Lidar:
    """A 2D scanner: `scan` gives ranges (beams,), `points` turns ranges into ego-frame points."""

    def __init__(self, config: LidarConfig = LidarConfig()):
        self.config = config
        half = config.fov / 2.0
        rel = np.linspace(-half, half, config.beams, endpoint=not config.full_circle)  # (B,) relative to offset
        self.step = float(rel[1] - rel[0])
        """angular spacing between neighbouring beams, rad"""
        self.start = config.angle_offset - half
        """angle of beam 0 in the ego frame, rad"""
        self.angles = config.angle_offset + rel
        """(B,) beam angles in the ego frame, rad"""
        self._cos, self._sin = np.cos(self.angles), np.sin(self.angles)  # (B,) each: beam unit vectors

    # ------------------------------------------------------------------------------------------------
    def scan(self, pose, walls, centres, radii, rng: np.random.Generator | None = None) -> np.ndarray:
        """Ranges (beams,) float64 from `pose` (3,) = (x, y, theta) against `walls` (W, 4) [x1, y1, x2, y2]
        and circles `centres` (P, 2) with `radii` (P,), all in the world frame. `rng` draws the range noise
        (required when `config.noise > 0`)."""
        cfg = self.config
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (3,):
            raise CrowdFMError(f"pose must have shape (3,), got {pose.shape}")
        check_finite("pose", pose)
        walls = _rows("walls", walls, 4)
        centres = _rows("centres", centres, 2)
        radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        if radii.shape != (len(centres),):
            raise CrowdFMError(f"radii must have shape ({len(centres)},) to match centres, got {radii.shape}")
        check_finite("radii", radii)
        if np.any(radii < 0):
            raise CrowdFMError(f"radii must be >= 0, got {radii[radii < 0][:3].tolist()}")
        if cfg.noise > 0 and rng is None:
            raise CrowdFMError(f"LidarConfig.noise={cfg.noise} > 0 needs an rng (numpy.random.Generator)")

        c, s = np.cos(pose[2]), np.sin(pose[2])
        rot = np.array([[c, s], [-s, c]])  # world -> ego rotation, applied as xy @ rot.T
        ends = (walls.reshape(-1, 2, 2) - pose[:2]) @ rot.T  # (W, 2, 2) ego frame
        ego_centres = (centres - pose[:2]) @ rot.T  # (P, 2) ego frame

        wall_beam, wall_t = self._walls(ends[:, 0], ends[:, 1])  # (K1,) each
        circle_beam, circle_t = self._circles(ego_centres, radii)  # (K2,) each
        ranges = np.full(cfg.beams, cfg.range)  # (B,)
        np.minimum.at(ranges, np.concatenate([wall_beam, circle_beam]), np.concatenate([wall_t, circle_t]))
        if cfg.noise > 0:
            hit = ranges < cfg.range
            noisy = ranges[hit] + rng.normal(0.0, cfg.noise, size=int(hit.sum()))
            ranges[hit] = np.clip(noisy, 0.0, cfg.range)
        return ranges

    def points(self, ranges) -> np.ndarray:
        """Ego-frame points (n, 2) of the beams whose range is below the maximum (the returns)."""
        ranges = np.asarray(ranges, dtype=np.float64)
        if ranges.shape != (self.config.beams,):
            raise CrowdFMError(f"ranges must have shape ({self.config.beams},), got {ranges.shape}")
        hit = ranges < self.config.range
        return ranges[hit, None] * np.stack([self._cos[hit], self._sin[hit]], axis=1)

    # ------------------------------------------------------------------------------------------------
    def _windows(self, bearing: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every beam within `half` (n,) rad of `bearing` (n,) (ego-frame angles), with one beam of margin each
        side, as flat pairs: (count (n,) beams per obstacle, beam (K,) their indices, grouped by obstacle)."""
        rel = np.mod(bearing - self.start, TWO_PI)[:, None] + np.array([-TWO_PI, 0.0, TWO_PI])  # (n, 3) wraps
        lo = np.maximum(np.ceil((rel - half[:, None]) / self.step).astype(np.int64) - 1, 0)  # (n, 3)
        hi = np.minimum(np.floor((rel + half[:, None]) / self.step).astype(np.int64) + 1, self.config.beams - 1)
        counts = np.maximum(hi - lo + 1, 0).ravel()  # (3n,) beams per window
        offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)  # (K,) 0, 1, ..
        return counts.reshape(-1, 3).sum(axis=1), np.repeat(lo.ravel(), counts) + offsets

    def _walls(self, p1: np.ndarray, p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(beam (K,), t (K,)) hits of the walls p1 -> p2 (W, 2) (ego frame, sensor at the origin)."""
        e = p2 - p1  # (W, 2)
        along = np.clip(-np.einsum("wi,wi->w", p1, e) / np.maximum(np.einsum("wi,wi->w", e, e), 1e-300), 0, 1)
        closest = np.hypot(*(p1 + along[:, None] * e).T)  # (W,) distance from the sensor to each wall
        near = closest <= self.config.range
        p1, p2, e, closest = p1[near], p2[near], e[near], closest[near]
        # angular window: the shorter arc between the end bearings (all around when the sensor is on the wall)
        a1, a2 = np.arctan2(p1[:, 1], p1[:, 0]), np.arctan2(p2[:, 1], p2[:, 0])
        span = np.mod(a2 - a1 + np.pi, TWO_PI) - np.pi  # (W,) in [-pi, pi)
        count, beam = self._windows(a1 + span / 2, np.where(closest > 0, np.abs(span) / 2, np.pi))
        # beam t*d = p1 + u*e  =>  t = (p1 x e) / (d x e),  u = (p1 x d) / (d x e)
        dx, dy = self._cos.take(beam), self._sin.take(beam)  # (K,)
        ex, ey, px, py = (np.repeat(v, count) for v in (e[:, 0], e[:, 1], p1[:, 0], p1[:, 1]))  # (K,) each
        denom = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (px * ey - py * ex) / denom
            u = (px * dy - py * dx) / denom
        hit = (denom != 0) & (t >= 0) & (u >= 0) & (u <= 1)
        return beam[hit], t[hit]

    def _circles(self, centres: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(beam (K,), t (K,)) hits of the circles `centres` (P, 2) (ego frame) of `radii` (P,)."""
        dist = np.hypot(centres[:, 0], centres[:, 1])  # (P,)
        near = dist - radii < self.config.range
        centres, radii, dist = centres[near], radii[near], dist[near]
        half = np.where(dist <= radii, np.pi, np.arcsin(np.minimum(radii / np.maximum(dist, 1e-300), 1.0)))
        count, beam = self._windows(np.arctan2(centres[:, 1], centres[:, 0]), half)
        # |t d - c|^2 = r^2  =>  t = b -+ sqrt(b^2 - |c|^2 + r^2), b = d . c
        cx, cy, r = (np.repeat(v, count) for v in (centres[:, 0], centres[:, 1], radii))  # (K,) each
        b = self._cos.take(beam) * cx + self._sin.take(beam) * cy
        disc = b * b - (cx * cx + cy * cy) + r * r
        root = np.sqrt(np.maximum(disc, 0.0))
        t = np.where(b - root >= 0, b - root, b + root)
        hit = (disc >= 0) & (t >= 0)
        return beam[hit], t[hit]

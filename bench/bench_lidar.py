"""Time of one 1080-beam LiDAR scan against 40 walls and a growing number of pedestrian circles.

    python bench/bench_lidar.py            # prints a table, writes bench/results/bench_lidar.json

The scene: a 24 m x 24 m room (4 walls) with 36 internal wall segments up to 4 m long, and circles of radius
0.35 m scattered within 10 m of the sensor (the range), the robot in the middle. Two variants:
- `windowed`: `crowdfm.sim.lidar.Lidar.scan` (each obstacle against the beams in its angular window);
- `dense`: the plain broadcast over beams x walls and beams x circles, written here as the baseline (and as a
  cross-check: both must agree to 1e-9).
The ratio is dense / windowed (> 1: the windowed scan is faster).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from crowdfm import provenance
from crowdfm.sim.lidar import Lidar, LidarConfig
from timing import median_ms

CIRCLES = (35, 100, 500, 1000)
WALLS = 40
REPEATS = 200


def scene(circles: int, rng: np.random.Generator):
    s = 12.0
    room = np.array([[-s, -s, s, -s], [s, -s, s, s], [s, s, -s, s], [-s, s, -s, -s]])
    start = rng.uniform(-s, s, (WALLS - 4, 2))
    inner = np.concatenate([start, start + rng.uniform(-4, 4, (WALLS - 4, 2))], axis=1)
    r = np.sqrt(rng.uniform(1.0, 100.0, circles))  # uniform over the disc, at least 1 m away
    phi = rng.uniform(-np.pi, np.pi, circles)
    centres = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    return np.array([0.0, 0.0, 0.3]), np.concatenate([room, inner]), centres, np.full(circles, 0.35)


def dense_scan(lidar: Lidar, pose, walls, centres, radii) -> np.ndarray:
    """Baseline: every beam against every wall and circle, (B, W) and (B, P) broadcasts, world frame."""
    ang = pose[2] + lidar.angles
    dx, dy = np.cos(ang)[:, None], np.sin(ang)[:, None]  # (B, 1)
    px, py = walls[:, 0] - pose[0], walls[:, 1] - pose[1]  # (W,)
    ex, ey = walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1]
    den = dx * ey - dy * ex  # (B, W)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (px * ey - py * ex) / den
        u = (px * dy - py * dx) / den
    wall_t = np.where((den != 0) & (t >= 0) & (u >= 0) & (u <= 1), t, np.inf).min(axis=1)
    wx, wy = centres[:, 0] - pose[0], centres[:, 1] - pose[1]  # (P,)
    b = dx * wx + dy * wy  # (B, P)
    disc = b * b - (wx * wx + wy * wy) + radii * radii
    root = np.sqrt(np.maximum(disc, 0.0))
    ct = np.where(b - root >= 0, b - root, b + root)
    circle_t = np.where((disc >= 0) & (ct >= 0), ct, np.inf).min(axis=1)
    return np.minimum(np.minimum(wall_t, circle_t), lidar.config.range)


def main() -> None:
    machine = provenance.machine()
    lidar = Lidar(LidarConfig(beams=1080))
    rows = []
    for n in CIRCLES:
        args = scene(n, np.random.default_rng(n))
        ranges = lidar.scan(*args)
        np.testing.assert_allclose(ranges, dense_scan(lidar, *args), rtol=0, atol=1e-9)
        repeats = REPEATS if n <= 100 else REPEATS // 4
        windowed = median_ms(lambda: lidar.scan(*args), repeats)
        dense = median_ms(lambda: dense_scan(lidar, *args), repeats)
        rows.append({"beams": 1080, "walls": WALLS, "circles": n, "returns": int(np.sum(ranges < 10.0)),
                     "repeats": repeats, "windowed_ms": windowed, "dense_ms": dense,
                     "dense_over_windowed": dense / windowed})
    print(f"machine: {machine['platform']}, {machine['processor']}, {machine['cpu_count']} CPUs, "
          f"numpy {machine['numpy']}, OMP_NUM_THREADS={machine['omp_num_threads']}, "
          f"load average {machine['load_average'][0]:.2f}")
    print(f"one scan, 1080 beams, {WALLS} walls, median")
    print(f"{'circles':>8} {'returns':>8} {'windowed ms':>12} {'dense ms':>9} {'dense/windowed':>15}")
    for r in rows:
        print(f"{r['circles']:>8} {r['returns']:>8} {r['windowed_ms']:>12.3f} {r['dense_ms']:>9.3f} "
              f"{r['dense_over_windowed']:>15.2f}")
    out = Path(__file__).resolve().parent / "results" / "bench_lidar.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

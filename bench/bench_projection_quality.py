"""What the projection does to candidates in crowded scenes: python bench/bench_projection_quality.py

200 seeded random scenes (clusters of LiDAR points and 10 moving pedestrians around the robot); per scene 64
candidates (smooth random trajectories from the robot's state: random direction and speed, random-walk
perturbation of the control points). For each we report the fraction that is collision-free (clearance >= 0 to
every obstacle over the 5 s horizon, with the projection's radii: robot 0.3 + point 0.1 / pedestrian 0.35;
and with the planner's tolerance of 0.1 m), within the speed bound (|v| <= 1.05 v_max at every sample) and
within the acceleration bound (|a| <= 1.05 a_max), before and after the projection (13 iterations, 20 nearest
points + 10 pedestrians). Writes bench/results/bench_projection_quality.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from crowdfm import provenance
from crowdfm.observation import Observation
from crowdfm.planning import costs
from crowdfm.planning.obstacles import build_obstacles
from crowdfm.planning.projection import Projection, ProjectionConfig
from crowdfm.trajectory import DEFAULT_BASIS as BASIS

NUM_SCENES, NUM_CANDIDATES = 200, 64


def random_scene(rng: np.random.Generator) -> Observation:
    obs = Observation.empty(goal=(10.0, 0.0), velocity=(rng.uniform(0, 1.0), 0.0))
    n_clusters = rng.integers(2, 6)
    centres = rng.uniform([-2, -4], [6, 4], (n_clusters, 2))
    centres = centres[np.linalg.norm(centres, axis=1) > 1.2]  # keep the robot itself clear
    pts = (centres[:, None] + rng.normal(0, 0.35, (len(centres), 30, 2))).reshape(-1, 2)
    pts = pts[np.linalg.norm(pts, axis=1) > 0.6][:100]
    obs.points[: len(pts)], obs.points_mask[: len(pts)] = pts, True
    xy = rng.uniform([-3, -5], [8, 5], (10, 2))
    xy = xy[np.linalg.norm(xy, axis=1) > 1.0]
    obs.peds[: len(xy)] = np.concatenate([xy, rng.normal(0, 0.8, (len(xy), 2))], axis=1)
    obs.peds_mask[: len(xy)] = True
    return obs


def random_candidates(rng: np.random.Generator) -> np.ndarray:
    angle = rng.uniform(-np.pi / 2, np.pi / 2, NUM_CANDIDATES)
    speed = rng.uniform(0.2, 1.3, NUM_CANDIDATES)
    lines = np.stack([BASIS.straight_line([0, 0], s * np.array([np.cos(a), np.sin(a)])) for a, s in zip(angle, speed)])
    walk = np.cumsum(rng.normal(0, 0.25, (NUM_CANDIDATES, 2, 11)), axis=2)
    walk[:, :, 0] = 0
    return lines + walk  # (K, 2, 11)


def fractions(coeffs: torch.Tensor, xy, mask, radii, cfg: ProjectionConfig) -> dict[str, float]:
    positions = BASIS.positions_torch(coeffs)
    c = coeffs.numpy().astype(np.float64)
    speed = np.linalg.norm(BASIS.velocities(c), axis=-1).max(axis=1)
    acc = np.linalg.norm(BASIS.accelerations(c), axis=-1).max(axis=1)
    clearance = costs.min_clearance(positions, xy, mask, radii, cfg.robot_radius).numpy()
    ok_v, ok_a = speed <= 1.05 * cfg.v_max, acc <= 1.05 * cfg.a_max
    return {
        "collision_free": float(np.mean(clearance >= 0)),
        "collision_free_tol_0.1": float(np.mean(clearance >= -0.1)),
        "speed_ok": float(np.mean(ok_v)),
        "accel_ok": float(np.mean(ok_a)),
        "all_ok_tol_0.1": float(np.mean((clearance >= -0.1) & ok_v & ok_a)),
    }


def main() -> None:
    torch.set_num_threads(2)
    machine = provenance.machine()
    rng = np.random.default_rng(2024)
    cfg = ProjectionConfig()
    proj = Projection(cfg)
    before, after, residuals = [], [], []
    for _ in range(NUM_SCENES):
        obs = random_scene(rng)
        cand = torch.tensor(random_candidates(rng), dtype=torch.float32)
        init = torch.tensor(np.stack([np.zeros(2), obs.velocity, obs.acceleration]), dtype=torch.float32)[None]
        near = build_obstacles(obs, cfg.num_static, cfg.num_dynamic, cfg.point_radius, cfg.ped_radius)
        every = build_obstacles(obs, None, None, cfg.point_radius, cfg.ped_radius)
        xy, mask = every.predict(torch.as_tensor(BASIS.times, dtype=torch.float32))[None], every.mask[None]
        out, residual, _ = proj.project(cand, init, near.states, near.mask, near.radii)
        before.append(fractions(cand, xy, mask, every.radii, cfg))
        after.append(fractions(out, xy, mask, every.radii, cfg))
        residuals.append(float(residual.median()))
    keys = list(before[0])
    table = {k: {"before": float(np.mean([b[k] for b in before])), "after": float(np.mean([a[k] for a in after]))}
             for k in keys}
    print(f"machine: {machine}")
    print(f"{NUM_SCENES} scenes x {NUM_CANDIDATES} candidates; median residual after projection "
          f"{np.median(residuals):.3f}")
    print(f"{'fraction of candidates':<26}{'before':>9}{'after':>9}{'ratio':>9}")
    for k in keys:
        b, a = table[k]["before"], table[k]["after"]
        print(f"{k:<26}{b:>9.3f}{a:>9.3f}{(a / b if b else float('inf')):>9.2f}")
    out = Path(__file__).resolve().parent / "results" / "bench_projection_quality.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "scenes": NUM_SCENES, "candidates": NUM_CANDIDATES,
                               "median_residual": float(np.median(residuals)), "fractions": table}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

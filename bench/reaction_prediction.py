"""Would predicting people's reaction to the robot beat constant velocity? An offline upper bound (issue 14).

    python bench/reaction_prediction.py RUN/cells/crowdfm/freiburg_35 [--episodes 30] [--near 3]
        [--json bench/results/reaction_prediction.json]

On a run's episode traces (the record keeps none: run a cell first), every 0.2 s, each pedestrian within `--near`
m of the robot is predicted 0.4-2 s ahead by
    cv              constant velocity (the planners' prediction; velocity over the last 0.1 s);
    react           the simulator's own social force from the robot (`sim.crowd.social_forces`, PEDSIM's
                    weights), integrated at 0.05 s along the robot's *real* future path, relaxing (tau) to the
                    present velocity as the person's desired one;
    react-inferred  the same, relaxing to the desired velocity that explains the present one under the robot's
                    present force (v - tau * F(now)), so the force already acting is not counted twice.
Both reaction rows know what no planner knows (the crowd model and the robot's future), so they bound what an
interactive prediction of the robot's influence could give. Prints median / p90 error (m) by look-ahead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from crowdfm import provenance
from crowdfm.eval.trace import Trace
from crowdfm.sim.crowd import CrowdConfig, social_forces

HORIZONS = (0.4, 0.8, 1.2, 2.0)
STEP = 0.05  # s, the integration step of the reaction rollouts
EVERY = 0.2  # s between prediction times
LAG = 0.1  # s, the finite difference of the present velocity
PREDICTORS = ("cv", "react", "react-inferred")


def robot_force(pos: np.ndarray, vel: np.ndarray, robot: np.ndarray, robot_vel: np.ndarray,
                config: CrowdConfig) -> np.ndarray:
    """(M, 2) weighted social force of the robot (position, velocity (2,)) on people at pos, vel (M, 2): the
    simulator's own `social_forces` with no pedestrian pairs, so only the robot's term is left."""
    none = np.zeros(0, dtype=np.int64)
    return social_forces(pos, vel, config, robot_position=robot, robot_velocity=robot_vel, pairs=(none, none))


def react(pos: np.ndarray, vel: np.ndarray, robot_path: np.ndarray, inferred: bool, config: CrowdConfig) -> np.ndarray:
    """(S, M, 2) positions after each STEP of people starting at pos, vel (M, 2), relaxing to a desired velocity
    and pushed by the robot moving along robot_path (S + 1, 2), STEP apart."""
    robot_vel = np.gradient(robot_path, STEP, axis=0)  # (S + 1, 2)
    desired = vel - config.tau * robot_force(pos, vel, robot_path[0], robot_vel[0], config) if inferred else vel
    out = []
    for s in range(len(robot_path) - 1):
        acc = (desired - vel) / config.tau + robot_force(pos, vel, robot_path[s], robot_vel[s], config)
        vel = vel + STEP * acc
        pos = pos + STEP * vel
        out.append(pos)
    return np.stack(out)


def episode_errors(trace: Trace, near: float, config: CrowdConfig) -> dict[str, dict[float, list]]:
    """Per predictor and horizon, the error arrays of one episode."""
    dt = float(np.median(np.diff(trace.t)))
    lag, every, stride = (max(1, int(round(x / dt))) for x in (LAG, EVERY, STEP))
    k_max = int(round(max(HORIZONS) / dt))
    steps = int(round(max(HORIZONS) / STEP))
    peds, valid, robot = trace.peds, trace.ped_valid, trace.robot[:, :2]
    dist = np.linalg.norm(peds - robot[:, None], axis=-1)  # (T, P)
    errors = {p: {h: [] for h in HORIZONS} for p in PREDICTORS}
    for t in range(lag, len(peds) - k_max, every):
        ok = valid[t] & valid[t - lag] & valid[t + k_max] & (dist[t] <= near)
        if not ok.any():
            continue
        pos, vel = peds[t][ok], (peds[t][ok] - peds[t - lag][ok]) / (lag * dt)  # (M, 2)
        path = robot[t + np.arange(steps + 1) * stride]  # (S + 1, 2)
        rollouts = {"react": react(pos, vel, path, False, config), "react-inferred": react(pos, vel, path, True, config)}
        for h in HORIZONS:
            truth = peds[t + int(round(h / dt))][ok]
            errors["cv"][h].append(np.linalg.norm(pos + vel * h - truth, axis=1))
            for name, roll in rollouts.items():
                errors[name][h].append(np.linalg.norm(roll[int(round(h / STEP)) - 1] - truth, axis=1))
    return errors


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cell", help="a run or bench cell folder with traces/episode_*.npz")
    ap.add_argument("--episodes", type=int, default=30, help="at most this many traces")
    ap.add_argument("--near", type=float, default=3.0, help="count pedestrians within this many m of the robot")
    ap.add_argument("--json", default=None, help="write the numbers here")
    args = ap.parse_args()
    paths = sorted(Path(args.cell).glob("traces/episode_*.npz"))[: args.episodes]
    if not paths:
        raise SystemExit(f"reaction_prediction: no traces/episode_*.npz under {args.cell}")
    config = CrowdConfig()
    pooled = {p: {h: [] for h in HORIZONS} for p in PREDICTORS}
    for path in tqdm(paths, desc="episodes", unit="ep"):
        for p, by_h in episode_errors(Trace.load(path), args.near, config).items():
            for h, parts in by_h.items():
                pooled[p][h].extend(parts)
    rows = {}
    print(f"{args.cell}: {len(paths)} episodes, pedestrians within {args.near:g} m; median / p90 error, m")
    print("| predictor | " + " | ".join(f"{h:g} s" for h in HORIZONS) + " |")
    print("|---|" + "---|" * len(HORIZONS))
    for p in PREDICTORS:
        e = {h: np.concatenate(pooled[p][h]) for h in HORIZONS}
        rows[p] = {f"{h:g}": {"median": float(np.median(e[h])), "p90": float(np.percentile(e[h], 90)),
                              "n": int(len(e[h]))} for h in HORIZONS}
        print(f"| {p} | " + " | ".join(f"{rows[p][f'{h:g}']['median']:.3f} / {rows[p][f'{h:g}']['p90']:.3f}"
                                      for h in HORIZONS) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": provenance.machine(), "cell": args.cell,
                                               "episodes": len(paths), "near": args.near, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

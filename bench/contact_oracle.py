"""Were the pedestrian contacts of a run avoidable? For each contact in a cell's traces, from the robot's state T s
before it, every manoeuvre of a grid of constant (acceleration, turn rate) pairs within the robot's limits
(`RobotSpec`: 0 <= v <= v_max, |a| <= a_max, |omega| <= omega_max) is rolled out for T + 1.5 s, and its clearance
(the smallest centre distance to any pedestrian less the world's contact distance, and to the walls less the robot
radius) is measured against
- "real": where the pedestrians actually went (as if they did not react to the robot), and
- "cv": their constant-velocity prediction from that moment (the velocity over the last 0.25 s; what the
  planner's tracker gives it), where keeping the present velocity (a = omega = 0) is reported too.
A contact with a free manoeuvre under "cv" is one the planner could have seen coming and left: the candidates or
their choice, not the prediction, missed it. Also printed: where the pedestrian came from (bearing in the robot's
frame: 0 ahead, +-180 behind) and the robot's speed.

    python bench/contact_oracle.py runs/x/cells/crowdfm/freiburg_35 [--lead 0.5 1 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from crowdfm import provenance
from crowdfm.eval.metrics import contact
from crowdfm.eval.trace import Trace, segment_distances
from crowdfm.robot import RobotSpec

ACCELERATIONS = 9
TURN_RATES = 13
EXTRA = 1.5
"""seconds rolled out beyond the contact time"""


def rollouts(x: float, y: float, h: float, v: float, steps: int, dt: float, robot: RobotSpec) -> np.ndarray:
    """(M, steps, 2) positions of the unicycle under each constant (a, omega) of the grid (M = 9 x 13)."""
    a, w = np.meshgrid(np.linspace(-robot.a_max, robot.a_max, ACCELERATIONS),
                       np.linspace(-robot.omega_max, robot.omega_max, TURN_RATES), indexing="ij")
    a, w = a.ravel(), w.ravel()  # (M,)
    px, py, heading, speed = (np.full(a.shape, float(s)) for s in (x, y, h, v))
    out = np.empty((len(a), steps, 2))
    for i in range(steps):
        speed = np.clip(speed + a * dt, 0.0, robot.v_max)
        heading = heading + w * dt
        px, py = px + speed * np.cos(heading) * dt, py + speed * np.sin(heading) * dt
        out[:, i, 0], out[:, i, 1] = px, py
    return out


KEEP = (ACCELERATIONS // 2) * TURN_RATES + TURN_RATES // 2
"""index of (a, omega) = (0, 0) in the grid: keep the present velocity"""


def best_clearance(trace: Trace, k0: int, futures: np.ndarray, valid: np.ndarray, robot: RobotSpec) -> tuple[float, float]:
    """(the largest clearance over the manoeuvres, that of keeping the present velocity) from step k0 against
    pedestrian positions futures (S, P, 2)."""
    dt = float(trace.t[1] - trace.t[0])
    x, y, h = trace.robot[k0]
    v = float(np.linalg.norm(trace.robot[k0, :2] - trace.robot[k0 - 1, :2]) / dt)
    paths = rollouts(x, y, h, v, len(futures), dt, robot)  # (M, S, 2)
    d = np.linalg.norm(paths[:, :, None, :] - futures[None], axis=-1)  # (M, S, P)
    d = np.where(valid[None], d, np.inf).min(axis=(1, 2)) - float(trace.ped_collision_distance)
    walls = np.inf if len(trace.walls) == 0 else (
        segment_distances(paths.reshape(-1, 2), trace.walls).min(axis=1).reshape(paths.shape[:2]).min(axis=1)
        - float(trace.robot_radius))  # (M,)
    clearance = np.minimum(d, walls)  # (M,)
    return float(clearance.max()), float(clearance[KEEP])


def analyse(trace: Trace, leads: list[float], robot: RobotSpec) -> dict | None:
    found = contact(trace)  # the benchmark's own first contact (crowdfm.eval.metrics)
    if found is None or found["kind"] != "pedestrian":
        return None
    k, j = int(np.searchsorted(trace.t, found["time"])), int(found["pedestrian"])
    dt = float(trace.t[1] - trace.t[0])
    lag = max(1, int(round(0.25 / dt)))
    heading = trace.robot[k, 2]
    rel = trace.peds[k, j] - trace.robot[k, :2]
    bearing = float(np.degrees(np.arctan2(rel[1], rel[0]) - heading))
    row = {"time": float(trace.t[k]), "bearing_deg": (bearing + 180.0) % 360.0 - 180.0,
           "robot_speed": float(np.linalg.norm(trace.robot[k, :2] - trace.robot[k - lag, :2]) / (lag * dt)),
           "ped_speed": float(np.linalg.norm(trace.peds[k, j] - trace.peds[k - lag, j]) / (lag * dt)), "leads": {}}
    for lead in leads:
        k0 = k - int(round(lead / dt))
        if k0 - lag < 0:
            continue
        steps = min(int(round((lead + EXTRA) / dt)), len(trace.t) - 1 - k0)
        real = trace.peds[k0 + 1:k0 + 1 + steps]  # (S, P, 2)
        real_valid = trace.ped_valid[k0 + 1:k0 + 1 + steps]
        velocity = (trace.peds[k0] - trace.peds[k0 - lag]) / (lag * dt)  # (P, 2)
        ahead = dt * np.arange(1, steps + 1)[:, None, None]
        cv = trace.peds[k0][None] + ahead * velocity[None]
        cv_valid = np.repeat((trace.ped_valid[k0] & trace.ped_valid[k0 - lag])[None], steps, axis=0)
        (real_best, _), (cv_best, cv_keep) = (best_clearance(trace, k0, real, real_valid, robot),
                                              best_clearance(trace, k0, cv, cv_valid, robot))
        row["leads"][str(lead)] = {"real": real_best, "cv": cv_best, "cv_keep": cv_keep}
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cells", nargs="+", help="run or cell folders holding traces/episode_*.npz")
    ap.add_argument("--lead", type=float, nargs="+", default=[0.5, 1.0, 2.0], help="seconds before the contact")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    robot = RobotSpec()
    out = {"machine": provenance.machine(), "robot": dataclasses.asdict(robot), "cells": {}}
    for folder in args.cells:
        rows = {}
        for path in sorted(Path(folder).glob("traces/episode_*.npz")):
            trace = Trace.load(path)
            if trace.outcome != "collision_pedestrian":
                continue
            row = analyse(trace, args.lead, robot)
            if row is not None:
                rows[path.stem] = row
        out["cells"][folder] = rows
        print(f"\n{folder}: {len(rows)} pedestrian contacts")
        print("| episode | t s | bearing deg | robot m/s | ped m/s | " + " | ".join(f"{l:g} s before: real / cv" for l in args.lead) + " |")
        print("|---|---|---|---|---|" + "---|" * len(args.lead))
        for name, r in rows.items():
            cells = [f"{r['leads'][str(l)]['real']:+.2f} / {r['leads'][str(l)]['cv']:+.2f}" if str(l) in r["leads"] else "-" for l in args.lead]
            print(f"| {name} | {r['time']:.1f} | {r['bearing_deg']:.0f} | {r['robot_speed']:.2f} | {r['ped_speed']:.2f} | " + " | ".join(cells) + " |")
        for lead in args.lead:
            got = [r["leads"][str(lead)] for r in rows.values() if str(lead) in r["leads"]]
            if got:
                print(f"{lead:g} s before: a free manoeuvre against the real future in {sum(g['real'] > 0 for g in got)}/{len(got)}, "
                      f"against the constant-velocity prediction in {sum(g['cv'] > 0 for g in got)}/{len(got)}, and keeping "
                      f"the present velocity was free under it in {sum(g['cv_keep'] > 0 for g in got)}/{len(got)}")
        behind = sum(abs(r["bearing_deg"]) > 90 for r in rows.values())
        print(f"pedestrian behind the robot's beam (|bearing| > 90 deg) at contact: {behind}/{len(rows)}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How far the constant-velocity prediction of a pedestrian is off, by look-ahead time.

Every planner here predicts the tracked pedestrians at constant velocity (`planning.obstacles.predict`). The
error of that prediction, h seconds ahead, is what the safety model's margins around people have to cover
(issue 14). Measured two ways:

- in the simulator, from episode traces (`Trace`, 40 Hz frames): the velocity at frame t is the finite difference
  over the last `lag` frames (the tracker reports the simulator's own velocity; one 25 ms frame is that velocity
  to within the crowd's 25 Hz integration), counted only for pedestrians within `near` m of the robot at t;
- on real people (ETH/UCY, `../shared/data/human`, 0.4 s frames): the velocity over the last frame step.

`bench/prediction_error.py` prints and saves the table; the README's safety-model section quotes it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from crowdfm.data.human import infer_frame_step, load_tracks
from crowdfm.errors import ConfigError
from crowdfm.eval.trace import Trace

HUMAN_FRAME_DT = 0.4
"""seconds per frame step of the ETH/UCY files (10 frame numbers)"""


def cv_errors(xy: np.ndarray, valid: np.ndarray, dt: float, horizons, lag: int = 1,
              keep: np.ndarray | None = None) -> dict[float, np.ndarray]:
    """Constant-velocity prediction errors, m, per look-ahead h in `horizons` (s).

    xy (T, P, 2) positions at frames `dt` s apart; valid (T, P) bool; keep (T, P) bool or None: which (frame,
    pedestrian) pairs count as prediction times. At frame t the velocity is (x_t - x_{t-lag}) / (lag dt), the
    prediction x_t + v h, the error its distance to x_{t+k} with k = round(h / dt) frames (h must be a positive
    multiple of dt to within 1 %). Pairs need the pedestrian valid at t - lag, t and t + k.
    Returns {h: errors (n_h,)}."""
    xy, valid = np.asarray(xy, np.float64), np.asarray(valid, bool)
    if xy.ndim != 3 or xy.shape[2] != 2 or valid.shape != xy.shape[:2]:
        raise ConfigError(f"xy must be (T, P, 2) and valid (T, P), got {xy.shape} and {valid.shape}")
    if not (isinstance(lag, int) and lag >= 1):
        raise ConfigError(f"lag must be an integer >= 1 frame, got {lag!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a positive number of seconds, got {dt!r}")
    keep = np.ones_like(valid) if keep is None else np.asarray(keep, bool)
    T = len(xy)
    out = {}
    for h in horizons:
        k = int(round(h / dt))
        if k < 1 or abs(k * dt - h) > 0.01 * h:
            raise ConfigError(f"horizon {h!r} s is not a positive multiple of the frame step {dt} s")
        if T <= lag + k:
            out[h] = np.zeros(0)
            continue
        now, past, future = slice(lag, T - k), slice(0, T - k - lag), slice(lag + k, T)
        ok = valid[now] & valid[past] & valid[future] & keep[now]  # (T', P)
        velocity = (xy[now] - xy[past]) / (lag * dt)  # (T', P, 2)
        error = np.linalg.norm(xy[now] + velocity * h - xy[future], axis=-1)  # (T', P)
        out[h] = error[ok]
    return out


def trace_errors(trace: Trace, horizons, near: float = 3.0, lag: int = 1) -> dict[float, np.ndarray]:
    """`cv_errors` of one episode's pedestrians, counted where they are within `near` m of the robot."""
    dt = float(np.median(np.diff(trace.t)))
    distance = np.linalg.norm(trace.peds - trace.robot[:, None, :2], axis=-1)  # (T, P)
    return cv_errors(trace.peds, trace.ped_valid, dt, horizons, lag, keep=distance <= near)


def human_errors(path: str | Path, horizons) -> dict[float, np.ndarray]:
    """`cv_errors` of every track of one ETH/UCY file (frames HUMAN_FRAME_DT apart; a gap in a track is invalid)."""
    tracks = load_tracks(path)
    step = infer_frame_step(tracks, str(path))
    parts = {h: [] for h in horizons}
    for frames, xy in tracks.values():
        index = (frames - frames[0]) // step
        dense = np.zeros((int(index[-1]) + 1, 1, 2))
        valid = np.zeros((int(index[-1]) + 1, 1), bool)
        dense[index, 0], valid[index, 0] = xy, True
        for h, e in cv_errors(dense, valid, HUMAN_FRAME_DT, horizons).items():
            parts[h].append(e)
    return {h: np.concatenate(p) if p else np.zeros(0) for h, p in parts.items()}


def summary(errors: dict[float, np.ndarray]) -> list[dict]:
    """Per horizon: n, median, p90 (m); None where there are no samples."""
    rows = []
    for h, e in errors.items():
        rows.append({"horizon": float(h), "n": int(len(e)),
                     "median": float(np.median(e)) if len(e) else None,
                     "p90": float(np.percentile(e, 90)) if len(e) else None})
    return rows


def growth_rate(rows: list[dict], key: str = "p90") -> float:
    """m/s: the slope through the origin of `key` error against look-ahead (least squares over the rows)."""
    h = np.array([r["horizon"] for r in rows if r[key] is not None])
    e = np.array([r[key] for r in rows if r[key] is not None])
    if len(h) == 0:
        raise ConfigError(f"no horizon has {key} errors to fit a growth rate to")
    return float(h @ e / (h @ h))

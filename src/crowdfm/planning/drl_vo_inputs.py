"""DRL-VO's observation (Xie & Dames, T-RO 2023; TempleRAIL/drl_vo_nav `drl_vo/src/`), built from `RawSensors`.

One flat float32 vector of OBS_SIZE = 19,202 values, in DRL-VO's order:

- the pedestrian kinematic map, 2 x 80 x 80 (12,800): x in [0, 20] m ahead, |y| <= 10 m, 0.25 m cells, row
  r = floor(x / 0.25), column c = floor((10 - y) / 0.25) (80 clamped to 79); the cell holds the pedestrian's own
  velocity (vx, vy) in the robot's axes (not relative to the robot), scaled v / 2 (`cnn_data_pub.py`,
  `track_ped_pub.py`); empty cells 0;
- the LiDAR map, 80 x 80 (6,400): the central 180 degrees of the scan as DRL-VO's 720 beams (Hokuyo UTM-30LX beams
  180..899 of 1080 over 270 degrees, 0.25 degrees apart, right to left), a no-return beam 0 (DRL-VO's NaN/inf -> 0,
  kept: see `central_scan`); the last HISTORY = 10 scans (20 Hz: 0.5 s), oldest first, each cut into 80 bins of 9
  beams -> a min row and a mean row (20 x 80), tiled 4 times down to 80 x 80, scaled 2 s / 30 - 1;
- the subgoal, 2: the pure-pursuit point 2 m ahead on the global path (`pure_pursuit.py`), robot frame, scaled g/2.

`DrlVoInputs` keeps the scan history of one episode; `pedestrian_map`, `scan_rows`, `lidar_map` and
`pure_pursuit_point` are the pieces, each a plain function of its inputs.
"""

from __future__ import annotations

import numpy as np

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.sensors import RawSensors

MAP_CELLS = 80
"""cells per side of the pedestrian map and the LiDAR map"""
MAP_CELL = 0.25
"""pedestrian map cell side, m"""
MAP_HALF_WIDTH = 10.0
"""the pedestrian map covers |y| <= this, m (and x in [0, 2 * this])"""
BEAMS = 720
"""DRL-VO's central scan: 720 beams over 180 degrees"""
BEAM_STEP = np.pi / BEAMS
"""0.25 degrees"""
BEAM_ANGLES = -np.pi / 2 + BEAM_STEP * np.arange(BEAMS)
"""(720,) ego-frame angles of the central scan's beams, right (-90 degrees) to left"""
BIN = 9
"""beams per bin: 720 / 9 = 80 bins"""
HISTORY = 10
"""scans in the LiDAR map (the last 10 at 20 Hz)"""
SCAN_SCALE = 30.0
"""the scan is scaled 2 s / 30 - 1 (the UTM-30LX's 30 m)"""
PED_SCALE = 2.0
"""velocities and the subgoal are scaled v / 2"""
LOOKAHEAD = 2.0
"""pure-pursuit lookahead on the global path, m"""
PED_SIZE = 2 * MAP_CELLS * MAP_CELLS
SCAN_SIZE = MAP_CELLS * MAP_CELLS
OBS_SIZE = PED_SIZE + SCAN_SIZE + 2
"""19,202"""


def pedestrian_map(people: np.ndarray) -> np.ndarray:
    """(2, 80, 80) float32 map of `people` (P, 4) ego-frame (x, y, vx, vy): cell [r, c] with r = floor(x / 0.25),
    c = floor((10 - y) / 0.25) holds (vx, vy) of a pedestrian with 0 <= x <= 20 and |y| <= 10 (unscaled; the
    last one listed wins a shared cell, as in DRL-VO's loop)."""
    people = np.asarray(people, np.float64).reshape(-1, 4)
    out = np.zeros((2, MAP_CELLS, MAP_CELLS), np.float32)
    x, y = people[:, 0], people[:, 1]
    inside = (x >= 0) & (x <= 2 * MAP_HALF_WIDTH) & (np.abs(y) <= MAP_HALF_WIDTH)
    for px, py, vx, vy in people[inside]:  # a loop, so that the last one wins a cell whatever numpy does
        r = min(int(np.floor(px / MAP_CELL)), MAP_CELLS - 1)
        c = min(int(np.floor((MAP_HALF_WIDTH - py) / MAP_CELL)), MAP_CELLS - 1)
        out[0, r, c], out[1, r, c] = vx, vy
    return out


def central_scan(sensors: RawSensors) -> np.ndarray:
    """(720,) DRL-VO's central scan from any scanner: each of BEAM_ANGLES reads the nearest beam of
    `sensors` (by angle; a beam outside the scanner's field of view reads no return). A no-return reading
    (>= range_max, NaN or inf) becomes 0, DRL-VO's quirk for NaN/inf, kept so that the inputs mean what its network
    was built for: "0" is "no return", and the collision term and the inference rules ignore zeros."""
    ranges = sensors.ranges
    n = len(ranges)
    index = np.round((BEAM_ANGLES - sensors.angle_min) / sensors.angle_increment).astype(np.int64)  # (720,)
    full_circle = n * sensors.angle_increment >= 2 * np.pi - 1e-9
    if full_circle:
        index %= n
        seen = np.ones(BEAMS, bool)
    else:
        seen = (index >= 0) & (index < n)
    out = np.zeros(BEAMS, np.float64)
    r = ranges[np.clip(index, 0, n - 1)]
    valid = seen & np.isfinite(r) & (r < sensors.range_max)
    out[valid] = r[valid]
    return out.astype(np.float32)


def scan_rows(scan: np.ndarray) -> np.ndarray:
    """(2, 80) float32: the min row and the mean row of a central scan (720,) over its 80 bins of 9 beams."""
    scan = np.asarray(scan, np.float32)
    if scan.shape != (BEAMS,):
        raise CrowdFMError(f"a central scan must have shape ({BEAMS},), got {scan.shape}")
    bins = scan.reshape(MAP_CELLS, BIN)  # (80, 9)
    return np.stack([bins.min(axis=1), bins.mean(axis=1)])


def lidar_map(history: np.ndarray) -> np.ndarray:
    """(80, 80) float32 scaled LiDAR map of `history` (10, 720) central scans, oldest first: rows 2n and 2n + 1
    the min and mean rows of scan n (20 x 80), that block tiled 4 times down, scaled 2 s / 30 - 1."""
    history = np.asarray(history, np.float32)
    if history.shape != (HISTORY, BEAMS):
        raise CrowdFMError(f"a scan history must have shape ({HISTORY}, {BEAMS}), got {history.shape}")
    block = np.concatenate([scan_rows(s) for s in history])  # (20, 80)
    tiled = np.tile(block, (MAP_CELLS // (2 * HISTORY), 1))  # (80, 80)
    return 2.0 * tiled / SCAN_SCALE - 1.0


def pure_pursuit_point(path: np.ndarray, position=(0.0, 0.0), lookahead: float = LOOKAHEAD) -> np.ndarray:
    """DRL-VO's pure-pursuit goal (2,) on `path` (L, 2) for a robot at `position` (2,) (`pure_pursuit.py`): the
    closest point of the polyline when it is farther than `lookahead`; else, from the segment of that point on,
    the first segment whose end is at least `lookahead` away, and on it the point at distance `lookahead` ahead
    (the circle's forward crossing); the path's end when no vertex is that far."""
    path = np.asarray(path, np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0 or not np.all(np.isfinite(path)):
        raise CrowdFMError(f"path must be a finite (L >= 1, 2) array, got shape {path.shape}")
    if not (np.isfinite(lookahead) and lookahead > 0):
        raise ConfigError(f"lookahead must be a positive number of metres, got {lookahead!r}")
    x = np.asarray(position, np.float64)
    keep = np.concatenate([[True], np.any(np.diff(path, axis=0) != 0, axis=1)])  # zero-length segments out
    path = path[keep]
    if len(path) == 1:
        return path[0].copy()
    start, seg = path[:-1], np.diff(path, axis=0)  # (S, 2) each
    length = np.hypot(seg[:, 0], seg[:, 1])  # (S,)
    unit = seg / length[:, None]
    along = np.clip(np.einsum("ij,ij->i", x - start, unit), 0.0, length)  # (S,)
    foot = start + along[:, None] * unit
    dist = np.hypot(*(foot - x).T)
    k = int(np.argmin(dist))
    if dist[k] > lookahead:
        return foot[k]
    end_dist = np.hypot(*(path[1:] - x).T)  # (S,) distance to each segment's end
    beyond = np.nonzero(end_dist[k:] >= lookahead)[0]
    if len(beyond) == 0:
        return path[-1].copy()
    k += int(beyond[0])
    rel = x - foot[k]  # from the (clamped) foot on segment k to the robot
    dx = float(rel @ unit[k])
    dy = float(rel[0] * unit[k, 1] - rel[1] * unit[k, 0])
    return foot[k] + (np.sqrt(max(lookahead**2 - dy**2, 0.0)) + dx) * unit[k]


class DrlVoInputs:
    """The observation builder of one episode: `reset()`, then `observe(sensors)` once per control step (20 Hz)
    -> (19202,) float32. Until HISTORY scans have come, the oldest one fills the missing places (DRL-VO waits for
    10 scans before it publishes; a planner cannot wait)."""

    def __init__(self, lookahead: float = LOOKAHEAD):
        self.lookahead = lookahead
        self.reset()

    def reset(self) -> None:
        self._history: list[np.ndarray] = []
        self.last_scan = np.zeros(BEAMS, np.float32)
        """(720,) the latest central scan (metres, 0 = no return)"""
        self.last_subgoal = np.zeros(2)
        """(2,) the latest pure-pursuit subgoal, ego frame, m (unscaled)"""

    def observe(self, sensors: RawSensors) -> np.ndarray:
        scan = central_scan(sensors)
        self._history = (self._history + [scan])[-HISTORY:]
        history = np.stack([self._history[0]] * (HISTORY - len(self._history)) + self._history)  # (10, 720)
        self.last_scan = scan
        self.last_subgoal = pure_pursuit_point(sensors.path, (0.0, 0.0), self.lookahead)
        return assemble(pedestrian_map(sensors.people), lidar_map(history), self.last_subgoal)


def assemble(ped_map: np.ndarray, scan_map: np.ndarray, subgoal: np.ndarray) -> np.ndarray:
    """(19202,) float32 = [ped_map (2, 80, 80) / 2, scan_map (80, 80) (already scaled), subgoal (2,) / 2]."""
    return np.concatenate([np.asarray(ped_map, np.float32).ravel() / PED_SCALE, np.asarray(scan_map, np.float32).ravel(),
                           np.asarray(subgoal, np.float32) / PED_SCALE]).astype(np.float32)

"""Human episodes from the ETH/UCY pedestrian recordings (docs/ARCHITECTURE.md "Learning").

Every recorded person, at every frame with enough history and a full future horizon, becomes one sample seen
from that person's point of view, as if they were the robot:

- ego frame: origin at the person's position, x along their current velocity (backward difference over the
  last frame step); when they are nearly stationary (< `stationary_speed`), x points to their subgoal instead
  (world x if they never move again);
- `Observation.peds`: the other people recorded at that frame, the `num_peds` nearest within `ped_range`,
  velocities by backward differences (zero for a track's first frame: a tracker has no velocity yet);
- `Observation.points`: a simulated LiDAR scan of everybody else's bodies (circles of `body_radius`), voxel
  downsampled like the simulator's (optional: `scan=False` leaves the point cloud empty; the scan costs
  ~0.3-0.6 ms a sample, 2-8x the rest: bench/bench_human.py);
- velocity and acceleration: backward differences over the last two frame steps (so a sample needs the current
  frame and the two before it);
- subgoal: the point `subgoal_distance` (3 m, as the simulator's global path) ahead along the person's whole
  remaining recorded path, or their last recorded position when less remains; `heading` points to it.
  We chose this over "the position at the end of the horizon" because it is what the robot sees in the
  simulator (a subgoal ~3 m ahead on the path to the goal), so models transfer between the two;
- goal: the person's last recorded position;
- `HumanSample.future`: what the person did over the horizon (5 s), linearly interpolated to the basis's
  N = 50 sample times, ego frame, starting at the origin. The horizon needs ceil(5 / 0.4) = 13 future frames.

Frames are taken as given; the frame step (10 in every shared file, one step = `frame_dt` = 0.4 s) is inferred
per file as the most common positive frame difference within tracks, and every difference must be a multiple
of it. A missing frame inside a track is a gap: no interpolation across it, so samples whose history or
horizon window crosses a gap are skipped.

Speed: people walk at ~1.3 m/s, faster than the robot's default v_max = 1.0 m/s. `HumanSample.speed` records
the person's mean speed over the horizon (path length / horizon) so that candidate generation on human data can
be configured at human speed (e.g. the projection's v_max set to the sample's speed bound) rather than
penalising a human-like candidate for being too fast.

Cite Pellegrini et al. (ICCV 2009, ETH) and Lerner et al. (2007, UCY) wherever results on these data are shown.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from crowdfm.errors import ConfigError, DataError
from crowdfm.observation import NUM_PEDS, NUM_POINTS, Observation
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

Tracks = dict[int, tuple[np.ndarray, np.ndarray]]
"""pedestrian id -> (frames (T,) int64 increasing, positions (T, 2) float64 metres)"""

MAX_VALUE = 1e6
"""largest frame number, id or coordinate (m) accepted in a file: beyond it velocities overflow float64 squares"""

HISTORY_STEPS = 2
"""frame steps of history a sample needs: one for the velocity, one more for the acceleration"""

PAST_TIMES = (0.5, 1.0, 1.5, 2.0, 2.5)
"""seconds before the present at which `sample_history` gives positions (the ego's own past path, its odometry,
and the observed people's): linear interpolation between recorded frames, masked where a track has no frame
(before its start, or across a gap)"""

# Recording locations: files of one location belong to one split (never tune on the scene you report).
_SCENES = {"biwi_eth": "eth", "biwi_hotel": "hotel", "crowds_zara": "zara", "students": "univ", "uni_examples": "univ"}


@dataclass(frozen=True)
class HumanConfig:
    """How a recorded person's view is turned into an `Observation` and an expert future."""

    frame_dt: float = 0.4
    """seconds per frame step (ETH/UCY are annotated at 2.5 Hz)"""
    basis: BernsteinBasis = field(default_factory=lambda: DEFAULT_BASIS)
    """horizon and sample times of the expert future (`basis.times`)"""
    num_peds: int = NUM_PEDS
    """tracked pedestrians kept per observation (the nearest)"""
    ped_range: float = 10.0
    """tracked pedestrians farther than this (m) are dropped"""
    body_radius: float = 0.2
    """radius (m) of a person's body as the LiDAR sees it"""
    subgoal_distance: float = 3.0
    """subgoal lookahead (m) along the person's remaining path"""
    stationary_speed: float = 0.2
    """below this speed (m/s) the ego x axis points to the subgoal instead of along the velocity"""
    scan: bool = True
    """simulate a LiDAR scan of the other bodies for the point cloud (False: empty point cloud)"""
    lidar_beams: int = 1080
    """beams of the simulated 360-degree LiDAR"""
    lidar_range: float = 10.0
    """LiDAR maximum range, m"""
    voxel: float = 0.16
    """voxel size (m) of the point-cloud downsampling"""
    num_points: int = NUM_POINTS
    """point-cloud points kept (nearest first)"""

    def __post_init__(self):
        if not isinstance(self.basis, BernsteinBasis):
            raise ConfigError(f"HumanConfig.basis must be a BernsteinBasis, got {type(self.basis).__name__}")
        for name in ("frame_dt", "ped_range", "body_radius", "subgoal_distance", "stationary_speed",
                     "lidar_range", "voxel"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"HumanConfig.{name} must be a positive finite number, got {v!r}")
        for name in ("num_peds", "lidar_beams", "num_points"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"HumanConfig.{name} must be an integer >= 1, got {v!r}")

    @property
    def horizon_steps(self) -> int:
        """future frame steps that cover the basis horizon: ceil(5 s / 0.4 s) = 13"""
        return math.ceil(self.basis.horizon / self.frame_dt - 1e-9)


@dataclass
class HumanSample:
    """One recorded person at one frame, seen as the robot."""

    observation: Observation
    """the person's view, ego frame"""
    future: np.ndarray
    """(N, 2) float32 what the person did over the horizon at `basis.times`, ego frame, future[0] = (0, 0)"""
    scene: str
    """recording location (`scene_name`): split by it"""
    source: str
    """file stem the sample came from"""
    ped_id: int
    """pedestrian id in the file"""
    frame: int
    """frame number of the sample's present"""
    speed: float
    """mean speed (m/s) over the horizon: path length of `future` / horizon"""


def scene_name(path: str | Path) -> str:
    """The recording location of a file: eth, hotel, zara, univ (students*, uni_examples), else the file stem."""
    stem = Path(path).stem
    for prefix, scene in _SCENES.items():
        if stem.startswith(prefix):
            return scene
    return stem


def load_tracks(path: str | Path) -> Tracks:
    """Read a whitespace-separated `frame pedestrian_id x y` file into per-pedestrian tracks sorted by frame.

    A malformed line (wrong column count, non-numeric, non-finite or beyond +-MAX_VALUE, non-integer frame or id)
    or a repeated (frame, id) raises DataError naming the file and line number.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DataError(f"cannot read human trajectory file {path}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise DataError(f"human trajectory file {path} is not a text file (byte {e.start}: "
                        f"{e.object[e.start:e.start + 1]!r} is not {e.encoding})") from None
    rows, lines = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 4:
            raise DataError(f"{path}:{lineno}: expected 4 columns (frame id x y), got {len(parts)}: {line.strip()!r}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise DataError(f"{path}:{lineno}: non-numeric value in {line.strip()!r}") from None
        lines.append(lineno)
    if not rows:
        raise DataError(f"{path}: no trajectory rows")
    data = np.asarray(rows)  # (R, 4)
    line_of = np.asarray(lines)  # (R,)
    for bad, what in ((~np.isfinite(data).all(axis=1), "non-finite value"),
                      ((np.abs(data) > MAX_VALUE).any(axis=1), f"value beyond +-{MAX_VALUE:g} (frames, ids, metres)"),
                      ((data[:, :2] != np.round(data[:, :2])).any(axis=1), "frame and pedestrian id must be integers")):
        if bad.any():
            k = int(np.argmax(bad))
            raise DataError(f"{path}:{line_of[k]}: {what}, got {data[k].tolist()}")
    frames, ids = data[:, 0].astype(np.int64), data[:, 1].astype(np.int64)
    order = np.lexsort((frames, ids))  # by id, then frame
    same = (ids[order][1:] == ids[order][:-1]) & (frames[order][1:] == frames[order][:-1])
    if same.any():
        k = int(np.argmax(same))
        raise DataError(f"{path}:{line_of[order][k + 1]}: pedestrian {ids[order][k]} appears twice at frame "
                        f"{frames[order][k]} (first at line {line_of[order][k]})")
    tracks: Tracks = {}
    starts = np.flatnonzero(np.r_[True, ids[order][1:] != ids[order][:-1]])
    for s, e in zip(starts, np.r_[starts[1:], len(order)]):
        idx = order[s:e]
        tracks[int(ids[idx[0]])] = (frames[idx], data[idx, 2:4].copy())
    return tracks


def infer_frame_step(tracks: Tracks, source: str = "tracks") -> int:
    """The most common positive frame difference within tracks; every difference must be a multiple of it."""
    diffs = np.concatenate([np.diff(f) for f, _ in tracks.values()])
    if diffs.size == 0:
        raise DataError(f"{source}: every track has a single frame, cannot infer the frame step")
    step = Counter(diffs.tolist()).most_common(1)[0][0]
    bad = diffs[diffs % step != 0]
    if bad.size:
        raise DataError(f"{source}: frame step inferred as {step}, but tracks have frame differences {sorted(set(bad.tolist()))[:5]} "
                        "that are not multiples of it")
    return int(step)


def _rotate_into(yaw: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """World vectors vec (E, ..., 2) into the ego axes of headings yaw (E,): R(-yaw) vec."""
    c = np.cos(yaw).reshape(-1, *([1] * (vec.ndim - 2)))
    s = np.sin(yaw).reshape(c.shape)
    return np.stack([c * vec[..., 0] + s * vec[..., 1], -s * vec[..., 0] + c * vec[..., 1]], axis=-1)


def _interp_matrix(times: np.ndarray, step_dt: float, steps: int) -> np.ndarray:
    """(N, steps + 1) linear interpolation weights from frames at 0, dt, ..., steps*dt to `times`."""
    u = np.clip(times / step_dt, 0.0, steps)
    lo = np.minimum(np.floor(u).astype(int), steps - 1)
    w = np.zeros((times.size, steps + 1))
    w[np.arange(times.size), lo] = 1.0 - (u - lo)
    w[np.arange(times.size), lo + 1] += u - lo
    return w


def _track_samples(frames: np.ndarray, xy: np.ndarray, step: int, stride: int, frame0: int, cfg: HumanConfig) -> dict:
    """Everything about one track's samples that needs only that track: arrays with leading dim S."""
    h, dt = cfg.horizon_steps, cfg.frame_dt
    ok = np.diff(frames) == step  # (T-1,) True where frames i, i+1 are consecutive
    run = np.r_[0, np.cumsum(ok)]  # (T,) number of consecutive links before index i
    i = np.arange(HISTORY_STEPS, len(frames) - h)  # candidate present indices
    contiguous = run[i + h] - run[i - HISTORY_STEPS] == h + HISTORY_STEPS
    i = i[contiguous & ((frames[i] - frame0) // step % stride == 0)]
    window = xy[i[:, None] + np.arange(h + 1)]  # (S, h+1, 2) present and future frames
    future = _interp_matrix(cfg.basis.times, dt, h) @ window  # (S, N, 2) world
    vel = (xy[i] - xy[i - 1]) / dt  # (S, 2)
    acc = (vel - (xy[i - 1] - xy[i - 2]) / dt) / dt  # (S, 2)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]  # (T,) arc length along the track
    target = np.minimum(arc[i] + cfg.subgoal_distance, arc[-1])  # (S,)
    subgoal = np.stack([np.interp(target, arc, xy[:, 0]), np.interp(target, arc, xy[:, 1])], axis=-1)  # (S, 2)
    speed = np.linalg.norm(np.diff(future, axis=1), axis=-1).sum(axis=1) / cfg.basis.horizon  # (S,)
    return dict(frame=frames[i], pos=xy[i], vel=vel, acc=acc, future=future, subgoal=subgoal,
                goal=np.broadcast_to(xy[-1], (len(i), 2)), speed=speed)


def _ego_yaw(vel: np.ndarray, to_subgoal: np.ndarray, stationary_speed: float) -> np.ndarray:
    """(S,) ego heading: along the velocity, or towards the subgoal when nearly stationary (else world x)."""
    moving = np.linalg.norm(vel, axis=1) >= stationary_speed
    direction = np.where(moving[:, None], vel, to_subgoal)  # (S, 2)
    return np.where(np.linalg.norm(direction, axis=1) > 1e-6, np.arctan2(direction[:, 1], direction[:, 0]), 0.0)


def _frame_table(tracks: Tracks, step: int, dt: float) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """frame -> (ids (P,), positions (P, 2), velocities (P, 2)) of everybody recorded at that frame."""
    ids, frames, pos, vel = [], [], [], []
    for pid, (f, xy) in tracks.items():
        v = np.zeros_like(xy)
        back = np.r_[False, np.diff(f) == step]  # previous frame present: backward difference
        v[back] = (xy[back] - xy[np.flatnonzero(back) - 1]) / dt
        ids.append(np.full(len(f), pid))
        frames.append(f)
        pos.append(xy)
        vel.append(v)
    ids, frames, pos, vel = map(np.concatenate, (ids, frames, pos, vel))
    order = np.argsort(frames, kind="stable")
    uniq, starts = np.unique(frames[order], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    return {int(fr): (ids[order[s:e]], pos[order[s:e]], vel[order[s:e]]) for fr, s, e in zip(uniq, starts, ends)}


def _nearest_peds(ego_ids, pos, yaw, ids, others_pos, others_vel, cfg: HumanConfig):
    """Tracked pedestrians for E egos at one frame among P people: (peds (E, M, 4), mask (E, M), their ids (E, M),
    -1 where masked)."""
    rel = _rotate_into(yaw, others_pos[None] - pos[:, None])  # (E, P, 2)
    rel_v = _rotate_into(yaw, np.broadcast_to(others_vel, rel.shape))  # (E, P, 2)
    dist = np.linalg.norm(rel, axis=-1)  # (E, P)
    dist = np.where((ids[None] == ego_ids[:, None]) | (dist > cfg.ped_range), np.inf, dist)
    m = min(cfg.num_peds, dist.shape[1])
    near = np.argsort(dist, axis=1, kind="stable")[:, :m]  # (E, m)
    mask = np.isfinite(np.take_along_axis(dist, near, axis=1))  # (E, m)
    tracks = np.concatenate([np.take_along_axis(rel, near[..., None], axis=1),
                             np.take_along_axis(rel_v, near[..., None], axis=1)], axis=-1)  # (E, m, 4)
    peds = np.zeros((len(pos), cfg.num_peds, 4))
    peds_mask = np.zeros((len(pos), cfg.num_peds), bool)
    peds[:, :m] = np.where(mask[..., None], tracks, 0.0)
    peds_mask[:, :m] = mask
    near_ids = np.full((len(pos), cfg.num_peds), -1, np.int64)
    near_ids[:, :m] = np.where(mask, ids[near], -1)
    return peds, peds_mask, near_ids


def _samples_of(path: str | Path, stride: int, min_speed: float, config: HumanConfig) -> tuple[dict, Tracks, int]:
    """The samples of one file (arrays with leading dim S, in frame order), its tracks and frame step."""
    if not (isinstance(stride, int) and stride >= 1):
        raise ConfigError(f"stride must be an integer >= 1, got {stride!r}")
    if not (math.isfinite(min_speed) and min_speed >= 0):
        raise ConfigError(f"min_speed must be a non-negative number, got {min_speed!r}")
    tracks = load_tracks(path)
    step = infer_frame_step(tracks, str(path))
    frame0 = min(int(f[0]) for f, _ in tracks.values())
    per_track = [(pid, _track_samples(f, xy, step, stride, frame0, config)) for pid, (f, xy) in tracks.items()]
    s = {k: np.concatenate([t[k] for _, t in per_track]) for k in per_track[0][1]}
    s["id"] = np.concatenate([np.full(len(t["frame"]), pid) for pid, t in per_track])
    keep = s["speed"] >= min_speed
    order = np.argsort(s["frame"][keep], kind="stable")
    return {k: v[keep][order] for k, v in s.items()}, tracks, step


def human_samples(path: str | Path, stride: int = 1, min_speed: float = 0.0,
                  config: HumanConfig = HumanConfig()) -> Iterator[HumanSample]:
    """Samples of one ETH/UCY file in frame order.

    The file is read and checked at once (bad input raises here); the observations are built as the returned
    iterator is consumed, so a caller can stop early without paying for every LiDAR scan.
    stride: keep every stride-th frame step (aligned across people, so a kept frame samples everybody).
    min_speed: skip samples whose mean speed over the horizon is below this (m/s): people standing still.
    """
    s, tracks, step = _samples_of(path, stride, min_speed, config)
    return _observe(s, _frame_table(tracks, step, config.frame_dt), config, scene_name(path), Path(path).stem)


def track_positions(frames: np.ndarray, xy: np.ndarray, query: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions of one track (frames (T,) increasing, xy (T, 2)) at the fractional frame numbers `query` (Q,):
    linear between the two recorded frames around each, which must be consecutive (`step` apart); (Q, 2) and a
    validity mask (Q,), False (position zero) before the track's first frame, after its last or across a gap."""
    count = len(frames)
    lo = np.searchsorted(frames, query, side="right") - 1  # (Q,) the last recorded frame <= query
    lo_c = np.clip(lo, 0, count - 1)
    exact = (lo >= 0) & (frames[lo_c] == query)
    up = np.clip(np.where(exact, lo_c, lo_c + 1), 0, count - 1)
    valid = (lo >= 0) & (exact | ((lo + 1 < count) & (frames[up] - frames[lo_c] == step)))
    w = np.where(exact, 0.0, (query - frames[lo_c]) / step)  # (Q,) weight of the later frame
    pos = (1.0 - w)[:, None] * xy[lo_c] + w[:, None] * xy[up]  # (Q, 2)
    return np.where(valid[:, None], pos, 0.0), valid


def sample_history(path: str | Path, stride: int = 1, min_speed: float = 0.0, config: HumanConfig = HumanConfig(),
                   times: tuple[float, ...] = PAST_TIMES) -> dict[str, np.ndarray]:
    """The recent past of every sample of `human_samples(path, stride, min_speed, config)`, in the same order:

        ped_id (S,), frame (S,)       the sample's key (as `HumanSample`)
        past (S, H, 2)                the person's own positions `times` seconds ago (their odometry), ego frame
        past_mask (S, H)              True where recorded
        peds_past (S, M, H, 2)        the positions then of the people in `Observation.peds` (same rows), ego frame
        peds_past_mask (S, M, H)      True where that person was recorded then (False on padded rows)

    Only the tracks are read (no LiDAR scan): cheap next to making the samples themselves."""
    s, tracks, step = _samples_of(path, stride, min_speed, config)
    table = _frame_table(tracks, step, config.frame_dt)
    lags = np.asarray(times, np.float64) / config.frame_dt * step  # (H,) frames before the present
    n, h, m = len(s["frame"]), len(times), config.num_peds
    out = {"ped_id": s["id"].astype(np.int64), "frame": s["frame"].astype(np.int64),
           "past": np.zeros((n, h, 2)), "past_mask": np.zeros((n, h), bool),
           "peds_past": np.zeros((n, m, h, 2)), "peds_past_mask": np.zeros((n, m, h), bool)}
    uniq, starts = np.unique(s["frame"], return_index=True)
    for fr, a, b in zip(uniq, starts, np.r_[starts[1:], n]):
        e = {k: v[a:b] for k, v in s.items()}
        yaw = _ego_yaw(e["vel"], e["subgoal"] - e["pos"], config.stationary_speed)
        ids, others_pos, others_vel = table[int(fr)]
        _, _, near = _nearest_peds(e["id"], e["pos"], yaw, ids, others_pos, others_vel, config)  # (E, M)
        query = fr - lags  # (H,)
        for k in range(b - a):
            for j, pid in enumerate([e["id"][k], *near[k]]):  # the ego, then the rows of its peds
                if pid < 0:
                    continue
                pos, ok = track_positions(*tracks[int(pid)], query, step)  # (H, 2) world, (H,)
                ego = np.where(ok[:, None], _rotate_into(yaw[k:k + 1], (pos - e["pos"][k])[None])[0], 0.0)
                if j == 0:
                    out["past"][a + k], out["past_mask"][a + k] = ego, ok
                else:
                    out["peds_past"][a + k, j - 1], out["peds_past_mask"][a + k, j - 1] = ego, ok
    return out


def _observe(s: dict, table: dict, config: HumanConfig, scene: str, source: str) -> Iterator[HumanSample]:
    """The samples `s` (arrays with leading dim S, sorted by frame) as HumanSamples, one frame at a time."""
    scanner = _Scanner(config) if config.scan else None
    uniq, starts = np.unique(s["frame"], return_index=True)
    for fr, a, b in zip(uniq, starts, np.r_[starts[1:], len(s["frame"])]):
        e = {k: v[a:b] for k, v in s.items()}  # the E egos at this frame
        yaw = _ego_yaw(e["vel"], e["subgoal"] - e["pos"], config.stationary_speed)
        ids, others_pos, others_vel = table[int(fr)]
        peds, peds_mask, _ = _nearest_peds(e["id"], e["pos"], yaw, ids, others_pos, others_vel, config)
        subgoal = _rotate_into(yaw, e["subgoal"] - e["pos"])  # (E, 2)
        goal = _rotate_into(yaw, e["goal"] - e["pos"])
        vel, acc = _rotate_into(yaw, e["vel"]), _rotate_into(yaw, e["acc"])
        future = _rotate_into(yaw, e["future"] - e["pos"][:, None])  # (E, N, 2)
        norm = np.linalg.norm(subgoal, axis=1, keepdims=True)
        heading = np.where(norm > 1e-6, subgoal / np.maximum(norm, 1e-12), np.array([1.0, 0.0]))
        for k in range(b - a):
            if scanner is not None:
                points, points_mask = scanner(e["pos"][k], yaw[k], others_pos[ids != e["id"][k]])
            else:
                points, points_mask = np.zeros((config.num_points, 2)), np.zeros(config.num_points, bool)
            obs = Observation(points=points, points_mask=points_mask, peds=peds[k], peds_mask=peds_mask[k],
                              heading=heading[k], subgoal=subgoal[k], goal=goal[k], velocity=vel[k],
                              acceleration=acc[k])
            yield HumanSample(observation=obs, future=future[k].astype(np.float32), scene=scene, source=source,
                              ped_id=int(e["id"][k]), frame=int(fr), speed=float(e["speed"][k]))


class _Scanner:
    """A LiDAR scan of the other bodies from one person's pose -> downsampled ego-frame points."""

    def __init__(self, cfg: HumanConfig):
        # Imported here: the simulator is needed only when a scan is asked for.
        from crowdfm.sim.lidar import Lidar, LidarConfig
        from crowdfm.sim.perception import downsample_points

        self.cfg = cfg
        self.downsample = downsample_points
        self.lidar = Lidar(LidarConfig(beams=cfg.lidar_beams, range=cfg.lidar_range))
        self.walls = np.zeros((0, 4))

    def __call__(self, position: np.ndarray, yaw: float, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pose = np.array([position[0], position[1], yaw])
        ranges = self.lidar.scan(pose, self.walls, centres, np.full(len(centres), self.cfg.body_radius))
        return self.downsample(self.lidar.points(ranges), voxel=self.cfg.voxel, num_points=self.cfg.num_points)

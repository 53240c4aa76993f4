"""Episode traces: everything the simulator did, per substep, plus what the planner chose, per control step.

A trace is saved as one ``.npz`` (``DIR/traces/episode_XXXX.npz``) and is enough to recompute the outcome
(`outcome_from_trace`), every metric (`crowdfm.eval.metrics`) and the animation (`crowdfm.viz.episode`) without
the simulator. Frame 0 is the state after ``World.reset``; frames 1.. follow each simulation substep.

The outcome rules (docs/ARCHITECTURE.md "The world"), re-implemented here on purpose rather than imported from the world,
so that a trace checks the simulator: after each substep, in this order,
pedestrian collision (a valid pedestrian's centre closer than ``ped_collision_distance``),
wall collision (a wall segment closer to the robot centre than ``robot_radius``),
success (robot centre closer than ``goal_radius`` to the goal), timeout (``t >= time_limit``).
The first frame with an event decides; within a frame the order above decides.
"""

from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from crowdfm.errors import DataError
from crowdfm.io import atomic_write
from crowdfm.sim.world import OUTCOMES  # the one list of outcome names (imported by users of this module)

_PRIORITY = ("collision_pedestrian", "collision_wall", "success", "timeout")
"""the order in which events are checked within one frame"""
TIME_EPS = 1e-9
"""timeout tolerance on the accumulated simulation time (the world uses the same)"""

_DTYPES = {"ped_valid": bool, "plan_candidates_mask": bool, "plan_safe": bool, "plan_tier": np.str_,
           "plan_waypoints": np.float32, "plan_candidates": np.float32}
"""array fields that are not float64: masks, and the plans (for drawing only: float32 halves the file)"""
_OPTIONAL = ("plan_tier",)
"""fields that traces written before them lack (they load with the field's default)"""
_SCALARS = ("robot_radius", "ped_collision_distance", "goal_radius", "time_limit", "shortest_path_length")


@dataclass
class Trace:
    t: np.ndarray
    """(T,) simulation time of each frame, s"""
    robot: np.ndarray
    """(T, 3) robot pose (x, y, theta), world frame"""
    peds: np.ndarray
    """(T, P, 2) pedestrian centres, world frame (P: every pedestrian of the episode, by id)"""
    ped_valid: np.ndarray
    """(T, P) bool, True where the pedestrian exists in that frame (False before a source adds it and after a
    sink removes it)"""
    walls: np.ndarray
    """(W, 4) wall segments [x1, y1, x2, y2]"""
    goal: np.ndarray
    """(2,) goal position, world frame"""
    robot_radius: float
    """robot body radius (wall collision distance), m"""
    ped_collision_distance: float
    """pedestrian collision when the centre distance is below this, m"""
    goal_radius: float
    """success when the robot centre is closer than this to the goal, m"""
    time_limit: float
    """episode time limit, s"""
    outcome: str
    """what the simulator reported: one of OUTCOMES"""
    shortest_path_length: float
    """length of the global path from the start at t = 0, m (the SPL reference)"""
    global_path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """(L, 2) the global path planned at t = 0"""
    plan_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(C,) time of each planning cycle, s"""
    plan_waypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    """(C, N, 2) chosen trajectory per cycle, world frame (float32)"""
    plan_candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0, 2)))
    """(C, K, N, 2) up to 16 candidate trajectories per cycle, world frame, float32 (K = 0 without candidates)"""
    plan_candidates_mask: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    """(C, K) bool, True where plan_candidates holds a real candidate"""
    plan_safe: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """(C,) bool, the plan's safe flag"""
    plan_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(C,) wall time of each plan() call, ms"""
    plan_tier: np.ndarray = field(default_factory=lambda: np.zeros(0, np.str_))
    """(C,) str: which selection rule chose the plan (`Plan.info["tier"]`; "evade" as "evade-candidate",
    "evade-escape" or "evade-stop" by the option taken), "" for planners without tiers and in traces written
    before the field existed"""

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "outcome":
                self.outcome = str(value)
            elif f.name in _SCALARS:
                self._check(f.name, np.ndim(value) == 0, "a scalar", np.shape(value))
                setattr(self, f.name, float(value))
            else:
                setattr(self, f.name, np.asarray(value, dtype=_DTYPES.get(f.name, np.float64)))
        if self.outcome not in OUTCOMES:
            raise DataError(f"trace field outcome must be one of {OUTCOMES}, got {self.outcome!r}")
        T = len(self.t)
        self._check("t", self.t.ndim == 1 and T >= 1, "(T,) with T >= 1", self.t.shape)
        if np.any(np.diff(self.t) <= 0):
            i = int(np.argmax(np.diff(self.t) <= 0))
            raise DataError(f"trace field t must increase, got t[{i}] = {self.t[i]} then t[{i + 1}] = {self.t[i + 1]}")
        self._check("robot", self.robot.shape == (T, 3), f"({T}, 3)", self.robot.shape)
        self._check("peds", self.peds.ndim == 3 and self.peds.shape[::2] == (T, 2), f"({T}, P, 2)", self.peds.shape)
        self._check("ped_valid", self.ped_valid.shape == self.peds.shape[:2], str(self.peds.shape[:2]),
                    self.ped_valid.shape)
        self._check("walls", self.walls.ndim == 2 and self.walls.shape[1] == 4, "(W, 4)", self.walls.shape)
        self._check("goal", self.goal.shape == (2,), "(2,)", self.goal.shape)
        self._check("global_path", self.global_path.ndim == 2 and self.global_path.shape[1] == 2, "(L, 2)",
                    self.global_path.shape)
        C = len(self.plan_t)
        w, c = self.plan_waypoints, self.plan_candidates
        self._check("plan_waypoints", w.ndim == 3 and w.shape[0] == C and w.shape[2] == 2, f"({C}, N, 2)", w.shape)
        self._check("plan_candidates", c.ndim == 4 and c.shape[0] == C and c.shape[2:] == (w.shape[1], 2),
                    f"({C}, K, {w.shape[1]}, 2)", c.shape)
        if len(self.plan_tier) == 0 and C > 0:  # a planner without tiers, or a trace older than the field
            self.plan_tier = np.full(C, "", np.str_)
        for name in ("plan_safe", "plan_ms", "plan_tier"):
            self._check(name, getattr(self, name).shape == (C,), f"({C},)", getattr(self, name).shape)
        self._check("plan_candidates_mask", self.plan_candidates_mask.shape == c.shape[:2], str(c.shape[:2]),
                    self.plan_candidates_mask.shape)
        for name in ("t", "robot", "peds", "walls", "goal"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise DataError(f"trace field {name} holds non-finite values")

    @staticmethod
    def _check(name: str, ok: bool, expected: str, got) -> None:
        if not ok:
            raise DataError(f"trace field {name} must have shape {expected}, got {got}")

    @classmethod
    def from_frames(cls, frames: list[dict], **rest) -> "Trace":
        """Stack World.frames records ``{t, robot (3,), peds (P_t, 2), ped_valid (P_t,), ped_ids (P_t,)}``; `rest`
        are the other fields. Pedestrian column k of the trace is the pedestrian with id k (`Crowd.ids`), so the
        number of rows may change from frame to frame (sources and sinks); a pedestrian absent from a frame is
        zero there with ped_valid False. Records without ped_ids are stacked as they are."""
        if not frames:
            raise DataError("a trace needs at least one frame, got none")
        if all("ped_ids" not in f for f in frames):
            peds = np.stack([f["peds"] for f in frames]).reshape(len(frames), -1, 2)
            valid = np.stack([f["ped_valid"] for f in frames]).reshape(len(frames), -1)
        else:
            ids = [np.asarray(f["ped_ids"], dtype=np.int64).reshape(-1) for f in frames]
            count = max(int(i.max(initial=-1)) + 1 for i in ids)
            peds = np.zeros((len(frames), count, 2))  # (T, P, 2)
            valid = np.zeros((len(frames), count), dtype=bool)  # (T, P)
            for k, (f, i) in enumerate(zip(frames, ids)):
                peds[k, i] = np.asarray(f["peds"]).reshape(-1, 2)
                valid[k, i] = np.asarray(f["ped_valid"]).reshape(-1)
        return cls(
            t=np.array([f["t"] for f in frames]),
            robot=np.stack([f["robot"] for f in frames]),
            peds=peds,
            ped_valid=valid,
            **rest,
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the trace as a compressed .npz, atomically (crowdfm.io.atomic_write: a kill mid-write leaves
        only a temporary file, which the runner deletes on resume)."""
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:  # a file object: np.savez would append ".npz" to a name
                np.savez_compressed(fh, **arrays)

        return atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Trace":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                values = {name: data[name] for name in data.files}
        except (OSError, ValueError, EOFError, KeyError, zlib.error, zipfile.BadZipFile) as e:
            raise DataError(f"cannot read trace {path}: {e}") from e
        missing = [f.name for f in fields(cls) if f.name not in values and f.name not in _OPTIONAL]
        if missing:
            raise DataError(f"trace {path} lacks fields {missing}")
        values = {f.name: values[f.name] for f in fields(cls) if f.name in values}
        return cls(**values)


def segment_distances(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance from each point (T, 2) to each segment (W, 4) [x1, y1, x2, y2]: (T, W)."""
    a, ab = walls[None, :, :2], walls[None, :, 2:] - walls[None, :, :2]  # (1, W, 2)
    rel = points[:, None, :] - a  # (T, W, 2)
    length2 = np.sum(ab * ab, axis=-1)  # (1, W); a degenerate segment is its point
    s = np.clip(np.sum(rel * ab, axis=-1) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)  # (T, W)
    return np.linalg.norm(rel - s[..., None] * ab, axis=-1)


def ped_distances(trace: Trace) -> np.ndarray:
    """(T, P) centre distance robot-pedestrian per frame; +inf where the pedestrian is not valid."""
    d = np.linalg.norm(trace.peds - trace.robot[:, None, :2], axis=-1)
    return np.where(trace.ped_valid, d, np.inf)


def outcome_from_trace(trace: Trace) -> str:
    """The outcome the rules give for this trace (module docstring); DataError if no frame ends the episode."""
    pos = trace.robot[:, :2]  # (T, 2)
    events = np.stack([
        np.min(ped_distances(trace), axis=1, initial=np.inf) < trace.ped_collision_distance,
        np.min(segment_distances(pos, trace.walls), axis=1, initial=np.inf) < trace.robot_radius,
        np.linalg.norm(pos - trace.goal, axis=1) < trace.goal_radius,
        trace.t >= trace.time_limit - TIME_EPS,
    ], axis=1)  # (T, 4) in _PRIORITY order
    events[0] = False  # frame 0 is the reset state: the world checks only after substeps
    frames = np.flatnonzero(events.any(axis=1))
    if len(frames) == 0:
        raise DataError(f"trace ends at t = {trace.t[-1]:.3f} s without an outcome event (time_limit "
                        f"{trace.time_limit} s)")
    return _PRIORITY[int(np.argmax(events[frames[0]]))]

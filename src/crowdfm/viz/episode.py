"""Animation of one episode from its trace: walls, global path, goal, pedestrians (circles with velocity arrows),
the robot (circle and heading), the planner's candidate trajectories (thin) and the chosen one (bold).

Kept cheap: frames are subsampled to about `fps` per simulated second and at most `max_frames`, on a small
figure. A pedestrian is drawn with radius ped_collision_distance - robot_radius, so that robot and pedestrian
circles touch exactly when the collision rule fires.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import os
from pathlib import Path

import numpy as np
from matplotlib import animation
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure  # a bare Figure, not pyplot: no GUI backend, no global figure state
from matplotlib.patches import Circle

from crowdfm.errors import ConfigError
if TYPE_CHECKING:  # only for annotations: viz sits below eval and imports nothing from it
    from crowdfm.eval.trace import Trace

OUTCOME_COLOURS = {"success": "tab:green", "collision_pedestrian": "tab:red", "collision_wall": "tab:orange",
                   "timeout": "tab:gray"}


def frame_indices(trace: Trace, fps: float = 5.0, max_frames: int = 300) -> np.ndarray:
    """(F,) increasing trace-frame indices about 1/fps s apart, first and last included, F <= max_frames."""
    if not (fps > 0 and max_frames >= 2):
        raise ConfigError(f"fps must be > 0 and max_frames >= 2, got fps={fps!r}, max_frames={max_frames!r}")
    span = trace.t[-1] - trace.t[0]
    count = int(min(max_frames, np.floor(span * fps) + 1))
    times = np.linspace(trace.t[0], trace.t[-1], max(count, 2))
    return np.unique(np.clip(np.searchsorted(trace.t, times), 0, len(trace.t) - 1))


def world_limits(trace: Trace, margin: float = 1.0) -> tuple[tuple[float, float], tuple[float, float]]:
    """(xlim, ylim) covering the walls, the robot's path and the goal."""
    pts = np.concatenate([trace.walls.reshape(-1, 2), trace.robot[:, :2], trace.goal[None]])  # (n, 2)
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    return (lo[0], hi[0]), (lo[1], hi[1])


def figure_size(trace: Trace, size: float) -> tuple[float, float]:
    """(width, height) in inches: `size` wide, the world's aspect tall (clipped to 0.4 .. 1.5), plus a title."""
    (x0, x1), (y0, y1) = world_limits(trace)
    return size, size * float(np.clip((y1 - y0) / (x1 - x0), 0.4, 1.5)) + 0.3


def draw_world(ax, trace: Trace) -> None:
    """Walls, the global path at t = 0 and the goal region, on equal axes covering the episode."""
    ax.add_collection(LineCollection(trace.walls.reshape(-1, 2, 2), colors="k", linewidths=1.5))
    if len(trace.global_path):
        ax.plot(*trace.global_path.T, ls="--", lw=0.8, color="0.5")
    ax.add_patch(Circle(trace.goal, trace.goal_radius, fill=False, ls=":", color="tab:green"))
    ax.plot(*trace.goal, marker="*", ms=10, color="tab:green")
    xlim, ylim = world_limits(trace)
    ax.set(xlim=xlim, ylim=ylim, aspect="equal")
    ax.tick_params(labelsize=6)


def _ped_velocities(trace: Trace, i: int) -> np.ma.MaskedArray:
    """(P, 2) pedestrian velocities at frame i by backward difference, masked where unknown."""
    if i == 0:
        return np.ma.masked_all(trace.peds.shape[1:])
    vel = (trace.peds[i] - trace.peds[i - 1]) / (trace.t[i] - trace.t[i - 1])
    known = trace.ped_valid[i] & trace.ped_valid[i - 1]
    return np.ma.masked_array(vel, mask=np.repeat(~known[:, None], 2, axis=1))


def render_episode(trace: Trace, path: str | os.PathLike, fps: float = 5.0, max_frames: int = 300,
                   size: float = 4.5, dpi: int = 80) -> Path:
    """Write the episode animation to `path` (.gif with Pillow; .mp4 needs ffmpeg), atomically. Returns path."""
    path = Path(path)
    if path.suffix == ".gif":
        writer = animation.PillowWriter(fps=fps)
    elif path.suffix == ".mp4" and animation.writers.is_available("ffmpeg"):
        writer = animation.FFMpegWriter(fps=fps)
    else:
        raise ConfigError(f"render path must end in .gif (or .mp4 when ffmpeg is installed), got {str(path)!r}")
    frames = frame_indices(trace, fps, max_frames)
    plan_of = np.searchsorted(trace.plan_t, trace.t[frames], side="right") - 1  # (F,) latest plan, -1 = none

    fig = Figure(figsize=figure_size(trace, size), dpi=dpi)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.9)  # fixed: a layout engine per frame is slow
    ax = fig.add_subplot()
    draw_world(ax, trace)
    P = trace.peds.shape[1]
    ped_r = max(trace.ped_collision_distance - trace.robot_radius, 0.05)
    peds = EllipseCollection(np.full(P, 2 * ped_r), np.full(P, 2 * ped_r), np.zeros(P), units="xy",
                             offsets=np.zeros((P, 2)), offset_transform=ax.transData, facecolors="tab:red")
    ax.add_collection(peds)
    ped_colours = np.tile(to_rgba("tab:red"), (P, 1))  # (P, 4) RGBA
    arrows = ax.quiver(np.zeros(P), np.zeros(P), np.zeros(P), np.zeros(P), angles="xy", scale_units="xy", scale=1.0,
                       color="tab:red", width=0.004)
    candidates = LineCollection([], colors="tab:blue", linewidths=0.5, alpha=0.5)
    ax.add_collection(candidates)
    (chosen,) = ax.plot([], [], color="tab:blue", lw=2.0)
    (trail,) = ax.plot([], [], color="tab:purple", lw=0.8)
    body = ax.add_patch(Circle((0, 0), trace.robot_radius, color="tab:purple", alpha=0.8))
    (heading,) = ax.plot([], [], color="k", lw=1.2)

    def draw(k: int):
        i, c = frames[k], plan_of[k]
        peds.set_offsets(trace.peds[i])
        ped_colours[:, 3] = np.where(trace.ped_valid[i], 0.6, 0.0)  # invisible where not valid
        peds.set_facecolor(ped_colours)
        vel = _ped_velocities(trace, i)
        arrows.set_offsets(trace.peds[i])
        arrows.set_UVC(vel[:, 0], vel[:, 1])
        x, y, th = trace.robot[i]
        body.center = (x, y)
        heading.set_data([x, x + 2 * trace.robot_radius * np.cos(th)], [y, y + 2 * trace.robot_radius * np.sin(th)])
        trail.set_data(trace.robot[: i + 1, 0], trace.robot[: i + 1, 1])
        if c >= 0:
            candidates.set_segments(list(trace.plan_candidates[c][trace.plan_candidates_mask[c]]))
            chosen.set_data(*trace.plan_waypoints[c].T)
            chosen.set_color("tab:blue" if trace.plan_safe[c] else "tab:red")
        ax.set_title(f"t = {trace.t[i]:5.1f} s    {trace.outcome}", fontsize=8)
        return peds, arrows, candidates, chosen, trail, body, heading

    anim = animation.FuncAnimation(fig, draw, frames=len(frames), blit=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")  # the writer picks the format by suffix
    try:
        anim.save(tmp, writer=writer, dpi=dpi)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path

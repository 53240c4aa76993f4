"""Episode animation and run overview from hand-made traces."""

import dataclasses

import numpy as np
import pytest
from PIL import Image

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.eval.trace import Trace
from crowdfm.viz.episode import frame_indices, render_episode
from crowdfm.viz.run_plot import plot_run

DT = 0.025


def make_trace(T=121, outcome="success", offset=0.0, C=None, K=3):
    """A robot crossing a box with two pedestrians (one vanishing halfway) and a planner log every 4 frames."""
    t = np.arange(T) * DT
    xy = np.c_[t, offset + 0.2 * np.sin(t)]
    peds = np.stack([np.c_[3 - t, np.full(T, 1.0)], np.c_[np.full(T, 1.5), -1 + 0.5 * t]], axis=1)  # (T, 2, 2)
    valid = np.ones((T, 2), bool)
    valid[T // 2:, 1] = False
    C = (T - 1) // 4 if C is None else C
    waypoints = xy[::4][:C, None] + np.linspace(0, 1, 10)[None, :, None] * np.array([1.0, 0.0])  # (C, 10, 2)
    cands = waypoints[:, None] + np.linspace(-0.5, 0.5, K)[None, :, None, None] * np.array([0.0, 1.0])
    return Trace(t=t, robot=np.c_[xy, np.full(T, 0.1)], peds=peds, ped_valid=valid,
                 walls=np.array([[-1, -2, 5, -2], [-1, 2, 5, 2]], float), goal=np.array([3.5, 0.0]), robot_radius=0.3,
                 ped_collision_distance=0.5, goal_radius=1.0, time_limit=30.0, outcome=outcome,
                 shortest_path_length=3.0, global_path=np.c_[np.linspace(0, 3.5, 8), np.zeros(8)],
                 plan_t=t[::4][:C], plan_waypoints=waypoints, plan_candidates=cands,
                 plan_candidates_mask=np.arange(K)[None, :] < np.arange(C)[:, None] % (K + 1),
                 plan_safe=np.arange(C) % 5 != 0, plan_ms=np.ones(C))


def test_frame_indices_subsample_to_fps_and_cap():
    trace = make_trace(T=401)  # 10 s of frames
    idx = frame_indices(trace, fps=5)
    assert idx[0] == 0 and idx[-1] == 400 and np.all(np.diff(idx) > 0)
    assert len(idx) == 51 and np.allclose(np.diff(trace.t[idx]), 0.2, atol=DT)
    capped = frame_indices(trace, fps=5, max_frames=10)
    assert len(capped) == 10 and capped[-1] == 400
    with pytest.raises(ConfigError, match="fps"):
        frame_indices(trace, fps=0)


def test_render_writes_an_animated_gif(tmp_path):
    path = render_episode(make_trace(), tmp_path / "renders" / "episode_0000.gif")
    assert [p.name for p in path.parent.iterdir()] == ["episode_0000.gif"]
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == 16  # 3 s at 5 fps, both ends included
        assert max(gif.size) <= 4.5 * 80


def test_render_without_candidates_plans_or_pedestrians(tmp_path):
    trace = make_trace(T=41, C=0)
    render_episode(trace, tmp_path / "a.gif")
    alone = dataclasses.replace(make_trace(T=41, K=0), peds=np.zeros((41, 0, 2)), ped_valid=np.zeros((41, 0), bool))
    render_episode(alone, tmp_path / "b.gif")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "b.gif"]
    with pytest.raises(ConfigError, match="gif"):
        render_episode(trace, tmp_path / "a.png")


def test_run_plot_writes_a_png(tmp_path):
    traces = [make_trace(outcome=o, offset=d) for o, d in
              [("success", 0.0), ("collision_pedestrian", 0.5), ("timeout", -0.5)]]
    path = plot_run(traces, tmp_path / "paths.png")
    with Image.open(path) as png:
        assert png.format == "PNG" and png.size[0] == 600 and 0.4 * 600 < png.size[1] < 1.5 * 600 + 30
        pixels = np.asarray(png.convert("RGB")).reshape(-1, 3).astype(int)
    green = np.array([44, 160, 44])  # tab:green, the successful path
    assert np.any(np.abs(pixels - green).sum(axis=1) < 30)
    with pytest.raises(CrowdFMError):
        plot_run([], tmp_path / "none.png")

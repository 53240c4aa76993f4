"""The constant-velocity prediction error (eval/prediction.py) against a plain loop and closed forms."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import ConfigError
from crowdfm.eval import prediction as P


def loop_errors(xy, valid, dt, h, lag, keep):
    k = round(h / dt)
    out = []
    for t in range(lag, len(xy) - k):
        for p in range(xy.shape[1]):
            if valid[t - lag, p] and valid[t, p] and valid[t + k, p] and keep[t, p]:
                vx = (xy[t, p, 0] - xy[t - lag, p, 0]) / (lag * dt)
                vy = (xy[t, p, 1] - xy[t - lag, p, 1]) / (lag * dt)
                out.append(math.hypot(xy[t, p, 0] + vx * h - xy[t + k, p, 0], xy[t, p, 1] + vy * h - xy[t + k, p, 1]))
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), lag=st.integers(1, 3))
def test_errors_match_a_plain_loop(seed, lag):
    rng = np.random.default_rng(seed)
    T, Pn = int(rng.integers(1, 30)), int(rng.integers(1, 4))
    xy = np.cumsum(rng.normal(0, 0.1, (T, Pn, 2)), axis=0)
    valid, keep = rng.random((T, Pn)) < 0.8, rng.random((T, Pn)) < 0.7
    got = P.cv_errors(xy, valid, 0.1, [0.1, 0.5, 1.0], lag=lag, keep=keep)
    for h in (0.1, 0.5, 1.0):
        np.testing.assert_allclose(np.sort(got[h]), np.sort(loop_errors(xy, valid, 0.1, h, lag, keep)), atol=1e-12)


def test_a_straight_walker_is_predicted_exactly_and_a_circling_one_by_the_chord_formula():
    t = np.arange(200) * 0.025
    line = np.stack([1.3 * t, 0.5 + 0 * t], axis=1)[:, None]  # (T, 1, 2)
    err = P.cv_errors(line, np.ones((200, 1), bool), 0.025, [1.0])[1.0]
    assert len(err) == 200 - 1 - 40 and err.max() < 1e-12
    # on a circle of radius R at angular speed w, with the exact tangent velocity (lag -> 0) the error after h is
    # |R (cos wh - 1, sin wh) - R w h (0, 1)| from (R, 0); a one-frame difference is close to it
    R, w, h = 2.0, 0.5, 1.0
    circle = np.stack([R * np.cos(w * t), R * np.sin(w * t)], axis=1)[:, None]
    want = math.hypot(R * (math.cos(w * h) - 1), R * math.sin(w * h) - R * w * h)
    err = P.cv_errors(circle, np.ones((200, 1), bool), 0.025, [h])[h]
    assert err == pytest.approx(np.full(len(err), want), abs=0.015)


def test_growth_rate_is_the_slope_through_the_origin_and_bad_input_is_named():
    rows = P.summary({0.5: np.array([0.1, 0.2, 0.3]), 1.0: np.array([0.2, 0.4, 0.6])})
    assert rows[0]["median"] == pytest.approx(0.2) and rows[1]["n"] == 3
    assert P.growth_rate(rows, "median") == pytest.approx(0.4)
    with pytest.raises(ConfigError, match="horizon"):
        P.cv_errors(np.zeros((5, 1, 2)), np.ones((5, 1), bool), 0.4, [0.5])
    with pytest.raises(ConfigError, match="lag"):
        P.cv_errors(np.zeros((5, 1, 2)), np.ones((5, 1), bool), 0.4, [0.4], lag=0)


def test_human_tracks_with_gaps_count_only_contiguous_frames(tmp_path):
    # pedestrian 1 walks at 1 m/s (0.4 m per 10 frames) and is missing at frame 30; pedestrian 2 stands still
    rows = [(f, 1, 0.04 * f, 0.0) for f in range(0, 80, 10) if f != 30] + [(f, 2, 5.0, 5.0) for f in range(0, 50, 10)]
    path = tmp_path / "scene.txt"
    path.write_text("\n".join(f"{f}\t{i}\t{x}\t{y}" for f, i, x, y in rows))
    err = P.human_errors(path, [0.4, 0.8])
    # walker at steps 0-2 and 4-7. h = 0.4 needs steps t-1, t, t+1: walker t in {1, 5, 6}, standing t in {1, 2, 3}
    assert len(err[0.4]) == 3 + 3 and err[0.4].max() < 1e-9
    # h = 0.8 needs t-1, t, t+2: walker t in {2, 5}, standing t in {1, 2}
    assert len(err[0.8]) == 2 + 2 and err[0.8].max() < 1e-9

"""The fused numba kernels against plain loops written from their definitions."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import CrowdFMError
from crowdfm.planning.kernels import alpha_d_step, hinge_offsets


def loop_alpha_d(xva, obstacles, radii, times, bound):
    """alpha_d_step by its definition, one (sample, time, slot) at a time, in float64."""
    B, N = xva.shape[1], len(times)
    R, sq = np.zeros((2, B, 3 * N)), np.zeros((3, B))
    for b in range(B):
        row = 0 if len(obstacles) == 1 else b
        for k, t in enumerate(times):
            for j in range(obstacles.shape[1]):
                ox, oy, vx, vy = obstacles[row, j]
                w = np.array([xva[0, b, k] - (ox + vx * t), xva[1, b, k] - (oy + vy * t)], np.float64)
                if not w.any():
                    w = np.array([1.0, 0.0])  # atan2(0, 0) = 0: pushed along +x
                dist = math.hypot(*w)
                target = max(1.0, radii[row, j] / dist)  # out to the circle when inside
                r = w - w * target  # position minus its target
                R[:, b, k] += r
                sq[0, b] += r @ r
            for part in range(2):
                i = N * (1 + part) + k
                v = xva[:, b, i].astype(np.float64)
                speed = math.hypot(*v)
                r = v - v * min(1.0, bound[i - N] / speed) if speed > 0 else np.zeros(2)
                R[:, b, i] = r
                sq[1 + part, b] += r @ r
    return R, sq


def problem(rng, B, O, N, shared, dtype):
    xva = rng.normal(0, 1.5, (2, B, 3 * N))
    obstacles = np.concatenate([rng.uniform(-2, 2, (1 if shared else B, O, 2)),
                                rng.normal(0, 0.5, (1 if shared else B, O, 2))], axis=2)
    radii = rng.uniform(0.0, 1.0, obstacles.shape[:2]) * (rng.random(obstacles.shape[:2]) < 0.8)  # some masked (0)
    times = np.linspace(0.0, 5.0, N)
    bound = np.r_[np.full(N, 1.0), np.full(N, 0.7)]
    return tuple(a.astype(dtype) for a in (xva, obstacles, radii, times, bound))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), B=st.integers(1, 5), O=st.integers(0, 6), N=st.integers(1, 9),
       shared=st.booleans(), dtype=st.sampled_from([np.float32, np.float64]))
def test_alpha_d_step_matches_the_loop(seed, B, O, N, shared, dtype):
    args = problem(np.random.default_rng(seed), B, O, N, shared, dtype)
    R, sq = alpha_d_step(*args)
    R_ref, sq_ref = loop_alpha_d(*(a.astype(np.float64) for a in args))
    tol = 1e-4 if dtype == np.float32 else 1e-10
    assert R.dtype == sq.dtype == dtype
    np.testing.assert_allclose(R, R_ref, rtol=tol, atol=tol)
    np.testing.assert_allclose(sq, sq_ref, rtol=tol, atol=tol)


def test_a_sample_on_a_centre_and_a_standing_robot_give_finite_residuals():
    N = 3
    xva = np.zeros((2, 1, 3 * N))  # at the origin, standing still
    obstacles = np.array([[[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0]]])  # one right on the robot, one near
    radii = np.array([[0.6, 0.6]])
    R, sq = alpha_d_step(xva, obstacles, radii, np.linspace(0, 1, N), np.ones(2 * N))
    assert np.isfinite(R).all() and np.isfinite(sq).all()
    R_ref, sq_ref = loop_alpha_d(xva, obstacles, radii, np.linspace(0, 1, N), np.ones(2 * N))
    np.testing.assert_allclose(R, R_ref, atol=1e-12)
    np.testing.assert_allclose(sq, sq_ref, atol=1e-12)


def test_bad_arrays_are_named():
    args = problem(np.random.default_rng(0), 2, 3, 4, True, np.float32)
    with pytest.raises(CrowdFMError, match="one float32 or float64 dtype"):
        alpha_d_step(args[0].astype(np.float64), *args[1:])
    with pytest.raises(CrowdFMError, match="do not fit"):
        alpha_d_step(args[0], args[1], args[2][:, :2], *args[3:])
    with pytest.raises(CrowdFMError, match=r"xva \(2, B, 3N\)"):
        alpha_d_step(args[0][0], *args[1:])


def loop_hinge_offsets(pos, obstacles, d2, draws):
    """hinge_offsets by its definition, one (row, time) at a time."""
    R, _, N = pos.shape
    g = np.zeros_like(pos, dtype=np.float64)
    for r in range(R):
        row = 0 if len(obstacles) == 1 else r // draws
        for k in range(N):
            excess = [float(np.sum((pos[r, :, k] - obstacles[row, :, j, k]) ** 2)) - d2[row, j]
                      for j in range(obstacles.shape[2])]
            if excess and min(excess) < 0:
                g[r, :, k] = pos[r, :, k] - obstacles[row, :, int(np.argmin(excess)), k]
    return g


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), sets=st.integers(1, 3), draws=st.integers(1, 4), O=st.integers(0, 7),
       N=st.integers(1, 9), shared=st.booleans(), dtype=st.sampled_from([np.float32, np.float64]))
def test_hinge_offsets_match_the_loop(seed, sets, draws, O, N, shared, dtype):
    rng = np.random.default_rng(seed)
    S = 1 if shared else sets
    pos = rng.uniform(-2, 2, (sets * draws, 2, N))
    obstacles = rng.uniform(-2, 2, (S, 2, O, N))
    d2 = rng.uniform(0.0, 1.5, (S, O)) ** 2
    d2[rng.random((S, O)) < 0.2] = -np.inf  # masked slots
    args = tuple(a.astype(dtype) for a in (pos, obstacles, d2))
    g = hinge_offsets(*args, draws)
    assert g.dtype == dtype
    np.testing.assert_allclose(g, loop_hinge_offsets(*(a.astype(np.float64) for a in args), draws), atol=1e-5)


def test_hinge_offsets_errors_are_named():
    pos, obstacles, d2 = np.zeros((4, 2, 3)), np.zeros((2, 2, 5, 3)), np.zeros((2, 5))
    with pytest.raises(CrowdFMError, match="do not fit"):
        hinge_offsets(pos, obstacles, d2, 3)  # 2 sets x 3 draws != 4 rows
    with pytest.raises(CrowdFMError, match="one float32 or float64 dtype"):
        hinge_offsets(pos.astype(np.float32), obstacles, d2, 2)

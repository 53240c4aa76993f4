"""Fused loops over (candidate, obstacle, time) for the planning cycle's distance work, compiled by numba.

Torch on a CPU runs each elementwise operation as a separate pass over the (obstacle, candidate, time) array:
with 30 obstacles, 64 candidates and 50 times that is 96k floats (384 kB, out of L1) written and read again six
to eight times per projection iteration, and the projection (13 iterations) spent most of its time there. These
kernels make one pass that keeps every intermediate in registers and writes only the per-(candidate, time)
result. They are plain loops (each tested against the torch expressions and plain references they replace); numba
compiles them on first use (cached on disk, `cache=True`), releases the GIL (`nogil=True`) and runs on the
calling thread, so they follow the process's thread policy (`crowdfm.threads`).

    R, sq = alpha_d_step(xva, obstacles, radii, times, bound)   # PRIEST's alpha/d step (`planning/projection.py`)
    g = hinge_offsets(pos, obstacles_xy, d2, draws)            # the guidance hinge's offsets (`planning/guidance.py`)

Arrays are numpy, C-contiguous, float32 or float64 (all of one dtype); `torch.Tensor.numpy()` shares memory.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from crowdfm.errors import CrowdFMError


@numba.njit(cache=True, nogil=True, error_model="numpy")  # numpy's error model: x / 0 is inf, not a branch
def _alpha_d_step(xva, obstacles, radii, times, bound, R, sq):
    """xva (2, B, 3N) positions, velocities, accelerations; obstacles (S, O, 4) x, y, vx, vy with S = 1 (shared)
    or B; radii (S, O); times (N,); bound (2N,) speed then acceleration bounds. Out: R (2, B, 3N), sq (3, B).
    See `alpha_d_step`."""
    B, N = xva.shape[1], times.shape[0]
    O = obstacles.shape[1]
    shared = obstacles.shape[0] == 1
    zero, one = xva.dtype.type(0.0), xva.dtype.type(1.0)
    # A row is copied into local buffers and accumulated there: the inner loops over the times then read and
    # write memory the compiler knows to be distinct, and they vectorise (a scalar sum would not: it may not
    # reassociate a float sum).
    px, py = np.empty(N, xva.dtype), np.empty(N, xva.dtype)
    sx, sy, acc = np.empty(N, xva.dtype), np.empty(N, xva.dtype), np.empty(N, xva.dtype)
    for b in range(B):
        row = 0 if shared else b
        for k in range(N):
            px[k], py[k] = xva[0, b, k], xva[1, b, k]
            sx[k] = zero
            sy[k] = zero
            acc[k] = zero
        for j in range(O):
            ox, oy = obstacles[row, j, 0], obstacles[row, j, 1]
            vx, vy = obstacles[row, j, 2], obstacles[row, j, 3]
            a = radii[row, j]
            for k in range(N):
                wx = px[k] - (ox + vx * times[k])
                wy = py[k] - (oy + vy * times[k])
                d2 = wx * wx + wy * wy
                centre = one if d2 == zero else zero  # exactly on the centre: pushed along +x, as atan2(0, 0) = 0
                wx += centre
                d2 += centre
                s = a / math.sqrt(d2) - one  # the push factor, a / |w| - 1 inside the circle ...
                s = max(zero, s)  # ... else 0
                sx[k] += wx * s
                sy[k] += wy * s
                acc[k] += d2 * s * s
        total = zero
        for k in range(N):
            R[0, b, k], R[1, b, k] = -sx[k], -sy[k]
            total += acc[k]
        sq[0, b] = total
        for part in range(2):  # velocity, then acceleration: the part beyond the bound
            total = zero
            for k in range(part * N, (part + 1) * N):
                x, y = xva[0, b, N + k], xva[1, b, N + k]
                scale = one - bound[k] / math.sqrt(x * x + y * y)
                scale = max(zero, scale)
                R[0, b, N + k], R[1, b, N + k] = x * scale, y * scale
                total += (x * scale) * (x * scale) + (y * scale) * (y * scale)
            sq[1 + part, b] = total


def alpha_d_step(xva: np.ndarray, obstacles: np.ndarray, radii: np.ndarray, times: np.ndarray,
                 bound: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PRIEST's alpha/d step for circular obstacles and the speed and acceleration bounds, with its residuals.

    For every candidate b and time t_k, with w_j = p_bk - o_j(t_k) the offset from obstacle j predicted at constant
    velocity (o_j(t) = o_j + v_j t) and a_j its circle radius, the obstacle target is the offset pushed out to the
    circle, o_j + w_j max(1, a_j / |w_j|), so the residual is r_oj = -w_j s_j with s_j = max(a_j / |w_j| - 1, 0).
    A sample exactly on a centre (w = 0) is taken as offset by (1, 0), the reference's atan2(0, 0) = 0; a slot of
    radius 0 contributes nothing (masked slots). The velocity target is v scaled down to |v| <= v_max, so
    r_v = v max(1 - v_max / |v|, 0), and the same for the acceleration.

    xva (2, B, 3N): x and y rows of the positions, velocities and accelerations at the N times; obstacles
    (1 or B, O, 4); radii (1 or B, O) >= 0; times (N,); bound (2N,): the speed bound at each time, then the
    acceleration bound; one float dtype. Returns R (2, B, 3N) = [sum_j r_oj, r_v, r_a] and sq (3, B), the squared
    Frobenius norms of r_o (over every slot and time), r_v and r_a.
    """
    if xva.ndim != 3 or xva.shape[0] != 2 or obstacles.ndim != 3 or obstacles.shape[2] != 4:
        raise CrowdFMError(f"alpha_d_step: xva (2, B, 3N) and obstacles (S, O, 4), got {xva.shape} and {obstacles.shape}")
    B, N = xva.shape[1], times.shape[0]
    if (xva.shape[2] != 3 * N or obstacles.shape[0] not in (1, B) or radii.shape != obstacles.shape[:2]
            or bound.shape != (2 * N,)):
        raise CrowdFMError(f"alpha_d_step: obstacles {obstacles.shape}, radii {radii.shape}, times {times.shape} and "
                           f"bound {bound.shape} do not fit xva {xva.shape}")
    dtypes = {a.dtype for a in (xva, obstacles, radii, times, bound)}
    if len(dtypes) != 1 or xva.dtype not in (np.float32, np.float64):
        raise CrowdFMError(f"alpha_d_step: one float32 or float64 dtype for every array, got {sorted(map(str, dtypes))}")
    R, sq = np.empty_like(xva), np.empty((3, B), xva.dtype)
    _alpha_d_step(*(np.ascontiguousarray(a) for a in (xva, obstacles, radii, times, bound)), R, sq)
    return R, sq


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _hinge_offsets(pos, obstacles, d2, draws, g):
    """pos (R, 2, N); obstacles (S, 2, O, N) positions at the times; d2 (S, O) squared required distances (-inf:
    masked); rows r*draws .. r*draws+draws-1 of pos use set r (S = 1: all rows). Out g (R, 2, N)."""
    R, N = pos.shape[0], pos.shape[2]
    O = obstacles.shape[2]
    shared = obstacles.shape[0] == 1
    zero = pos.dtype.type(0.0)
    inf = pos.dtype.type(np.inf)
    best, bx, by = np.empty(N, pos.dtype), np.empty(N, pos.dtype), np.empty(N, pos.dtype)
    px, py = np.empty(N, pos.dtype), np.empty(N, pos.dtype)
    for r in range(R):
        row = 0 if shared else r // draws
        for k in range(N):
            px[k], py[k] = pos[r, 0, k], pos[r, 1, k]
            best[k] = inf
            bx[k] = zero
            by[k] = zero
        for j in range(O):
            need = d2[row, j]
            for k in range(N):
                wx = px[k] - obstacles[row, 0, j, k]
                wy = py[k] - obstacles[row, 1, j, k]
                excess = wx * wx + wy * wy - need
                closer = excess < best[k]  # strictly: the first slot wins a tie
                best[k] = excess if closer else best[k]
                bx[k] = wx if closer else bx[k]
                by[k] = wy if closer else by[k]
        for k in range(N):
            active = best[k] < zero
            g[r, 0, k] = bx[k] if active else zero
            g[r, 1, k] = by[k] if active else zero


def hinge_offsets(pos: np.ndarray, obstacles: np.ndarray, d2: np.ndarray, draws: int) -> np.ndarray:
    """The offsets the collision hinge's gradient needs (`crowdfm.planning.guidance`): for every trajectory row r
    and time t_k, with m* the slot of largest d_m^2 - ||p_rk - o_m(t_k)||^2 (the first of equals), the offset
    p_rk - o_m*(t_k) where that is positive (the hinge is active), else 0.

    pos (R, 2, N) positions; obstacles (S, 2, O, N) the slots' positions at the times, S = 1 (one set for every
    row) or R / draws (rows r * draws .. r * draws + draws - 1 use set r); d2 (S, O) the squared required distances,
    -inf for a masked slot (never the deepest); one float dtype. Returns g (R, 2, N).
    """
    if pos.ndim != 3 or pos.shape[1] != 2 or obstacles.ndim != 4 or obstacles.shape[1] != 2:
        raise CrowdFMError(f"hinge_offsets: pos (R, 2, N) and obstacles (S, 2, O, N), got {pos.shape} and {obstacles.shape}")
    R, N = pos.shape[0], pos.shape[2]
    S = obstacles.shape[0]
    if obstacles.shape[3] != N or d2.shape != (S, obstacles.shape[2]) or not (S == 1 or S * draws == R):
        raise CrowdFMError(f"hinge_offsets: obstacles {obstacles.shape} and d2 {d2.shape} with {draws} draws do not "
                           f"fit pos {pos.shape}")
    dtypes = {a.dtype for a in (pos, obstacles, d2)}
    if len(dtypes) != 1 or pos.dtype not in (np.float32, np.float64):
        raise CrowdFMError(f"hinge_offsets: one float32 or float64 dtype for every array, got {sorted(map(str, dtypes))}")
    g = np.empty_like(pos)
    _hinge_offsets(*(np.ascontiguousarray(a) for a in (pos, obstacles, d2)), int(draws), g)
    return g

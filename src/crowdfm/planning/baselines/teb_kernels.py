"""The time-elastic band's edges and normal equations as compiled loops (numba), for planner "cohan".

`teb_edges` writes each edge as numpy expressions over all edges of a type at once; at a band's size (tens to
hundreds of edges) numpy's cost there is the number of calls (~80 for the segment edge, each a pass over a
short array plus its dispatch), not their size. These kernels compute the same residuals and Jacobians edge by
edge with every intermediate in registers, in one call per edge type, and assemble the Levenberg-Marquardt
normal equations (J^T J in banded storage, J^T r) in one pass instead of a batched matmul and two bincounts.

They are the same formulas as `teb_edges`' functions (which stay the reference: each kernel is tested against
its function, the functions against finite differences), in the same order of operations where it matters, so
that a solve gives the same bands to rounding (`Problem(..., backend="numpy")` runs the reference).

Each edge kernel reads z (the whole state) through its index (E, K), writes the weighted residuals
sqrt(w) e into r (E * R,) and the weighted Jacobian sqrt(w) de/dv into J (E, R, K); per-edge constants are
(E,) arrays (points (E, 2)), the rest scalars. Compiled on first use and cached on disk (`cache=True`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model="numpy")  # numpy's error model: x / 0 is inf, as in teb_edges
TWO_PI = 2.0 * math.pi
LN2 = math.log(2.0)


@numba.njit(inline="always", **_JIT)
def _wrap(a):
    return (a + math.pi) % TWO_PI - math.pi


@numba.njit(inline="always", **_JIT)
def _inverse(n):
    return 1.0 / n if n > 1e-12 else 0.0


@numba.njit(inline="always", **_JIT)
def _interval(var, lo, hi, eps):
    """bound_to_interval: (value, derivative)."""
    below, above = lo + eps - var, var - (hi - eps)
    d = (1.0 if above > 0 else 0.0) - (1.0 if below > 0 else 0.0)
    return max(below, 0.0) + max(above, 0.0), d


@numba.njit(inline="always", **_JIT)
def _from_below(var, a, eps):
    if var < a + eps:
        return a + eps - var, -1.0
    return 0.0, 0.0


@numba.njit(inline="always", **_JIT)
def _from_above(var, a, eps):
    if var > a - eps:
        return var - (a - eps), 1.0
    return 0.0, 0.0


@numba.njit(inline="always", **_JIT)
def _segment(x1, y1, th1, x2, y2, th2, dT):
    """teb_edges._Segments for one segment: (dx, dy, c1, s1, dist, inv, idt, along, speed, gx, gy, gth, gdt, omega)."""
    dx, dy = x2 - x1, y2 - y1
    c1, s1 = math.cos(th1), math.sin(th1)
    dist = math.hypot(dx, dy)
    inv = _inverse(dist)
    idt = 1.0 / dT
    along = dx * c1 + dy * s1
    zz = 100.0 * along
    a = 1.0 / (1.0 + abs(zz))
    sig = zz * a
    speed = dist * sig * idt
    k = 100.0 * dist * a * a * idt
    sg = sig * idt * inv
    gx, gy = sg * dx + k * c1, sg * dy + k * s1
    gth = k * (dy * c1 - dx * s1)
    gdt = -speed * idt
    omega = _wrap(th2 - th1) * idt
    return dx, dy, c1, s1, dist, inv, idt, along, speed, gx, gy, gth, gdt, omega


@numba.njit(**_JIT)
def segment(z, index, sw, v_max, v_back, w_max, nominal, eps, r, J):
    """edge_segment: R = 7 components, K = 7 ([x1, y1, th1, x2, y2, th2, dT])."""
    for e in range(index.shape[0]):
        ix = index[e]
        x1, y1, th1, x2, y2, th2, dT = z[ix[0]], z[ix[1]], z[ix[2]], z[ix[3]], z[ix[4]], z[ix[5]], z[ix[6]]
        dx, dy, c1, s1, dist, inv, idt, along, speed, gx, gy, gth, gdt, omega = _segment(x1, y1, th1, x2, y2, th2, dT)
        Je = J[e]
        Je[:, :] = 0.0
        w = sw[e]
        # velocity
        val, d0 = _interval(speed, -v_back[e], v_max[e], eps)
        r[7 * e] = val * w[0]
        q = d0 * w[0]
        Je[0, 0], Je[0, 1], Je[0, 2], Je[0, 3], Je[0, 4], Je[0, 6] = -q * gx, -q * gy, q * gth, q * gx, q * gy, q * gdt
        # turn rate
        val, d1 = _interval(omega, -w_max[e], w_max[e], eps)
        r[7 * e + 1] = val * w[1]
        j5 = d1 * idt
        Je[1, 5], Je[1, 2], Je[1, 6] = j5 * w[1], -j5 * w[1], -j5 * omega * w[1]
        # nominal velocity
        r[7 * e + 2] = (speed - nominal[e]) * w[2]
        q = w[2]
        Je[2, 0], Je[2, 1], Je[2, 2], Je[2, 3], Je[2, 4], Je[2, 6] = -gx * q, -gy * q, gth * q, gx * q, gy * q, gdt * q
        # time optimal
        r[7 * e + 3] = dT * w[3]
        Je[3, 6] = w[3]
        # shortest path
        r[7 * e + 4] = dist * w[4]
        j3, j4 = dx * inv, dy * inv
        Je[4, 3], Je[4, 4], Je[4, 0], Je[4, 1] = j3 * w[4], j4 * w[4], -j3 * w[4], -j4 * w[4]
        # non-holonomic kinematics
        c2, s2 = math.cos(th2), math.sin(th2)
        cc, ss = c1 + c2, s1 + s2
        r[7 * e + 5] = (cc * dy - ss * dx) * w[5]
        q = w[5]
        Je[5, 0], Je[5, 3], Je[5, 1], Je[5, 4] = ss * q, -ss * q, -cc * q, cc * q
        Je[5, 2], Je[5, 5] = (-s1 * dy - c1 * dx) * q, (-s2 * dy - c2 * dx) * q
        # forward drive
        if along < 0.0:
            r[7 * e + 6] = -along * w[6]
            q = -w[6]
            Je[6, 3], Je[6, 4], Je[6, 0], Je[6, 1] = q * c1, q * s1, -q * c1, -q * s1
            Je[6, 2] = q * (dy * c1 - dx * s1)
        else:
            r[7 * e + 6] = 0.0


@numba.njit(**_JIT)
def acceleration(z, index, sw, acc_max, alpha_max, eps, r, J):
    """edge_acceleration: R = 2, K = 11 ([x1, y1, th1, x2, y2, th2, x3, y3, th3, dT1, dT2])."""
    for e in range(index.shape[0]):
        ix = index[e]
        x1, y1, th1 = z[ix[0]], z[ix[1]], z[ix[2]]
        x2, y2, th2 = z[ix[3]], z[ix[4]], z[ix[5]]
        x3, y3, th3 = z[ix[6]], z[ix[7]], z[ix[8]]
        dT1, dT2 = z[ix[9]], z[ix[10]]
        _, _, _, _, _, _, ia, _, va, gxa, gya, gtha, gdta, oa = _segment(x1, y1, th1, x2, y2, th2, dT1)
        _, _, _, _, _, _, ib, _, vb, gxb, gyb, gthb, gdtb, ob = _segment(x2, y2, th2, x3, y3, th3, dT2)
        f = 2.0 / (dT1 + dT2)
        acc = f * (vb - va)
        alpha = f * (ob - oa)
        half = 0.5 * f
        Je = J[e]
        Je[:, :] = 0.0
        w = sw[e]
        val, d0 = _interval(acc, -acc_max[e], acc_max[e], eps)
        r[2 * e] = val * w[0]
        g = d0 * f
        q = w[0]
        Je[0, 0], Je[0, 1], Je[0, 2] = g * gxa * q, g * gya * q, -g * gtha * q
        Je[0, 3], Je[0, 4], Je[0, 5] = -g * (gxa + gxb) * q, -g * (gya + gyb) * q, g * gthb * q
        Je[0, 6], Je[0, 7] = g * gxb * q, g * gyb * q
        Je[0, 9] = (-g * gdta - d0 * acc * half) * q
        Je[0, 10] = (g * gdtb - d0 * acc * half) * q
        val, d1 = _interval(alpha, -alpha_max[e], alpha_max[e], eps)
        r[2 * e + 1] = val * w[1]
        g = d1 * f
        q = w[1]
        j2, j8 = g * ia, g * ib
        Je[1, 2], Je[1, 8] = j2 * q, j8 * q
        Je[1, 5] = -(j2 + j8) * q
        Je[1, 9] = (g * oa * ia - d1 * alpha * half) * q
        Je[1, 10] = (-g * ob * ib - d1 * alpha * half) * q


@numba.njit(**_JIT)
def acceleration_start(z, index, sw, v0, w0, acc_max, alpha_max, eps, r, J):
    """edge_acceleration_start: R = 2, K = 7 ([x1, y1, th1, x2, y2, th2, dT])."""
    for e in range(index.shape[0]):
        ix = index[e]
        _, _, _, _, _, _, idt, _, speed, gx, gy, gth, gdt, omega = _segment(
            z[ix[0]], z[ix[1]], z[ix[2]], z[ix[3]], z[ix[4]], z[ix[5]], z[ix[6]])
        acc = (speed - v0[e]) * idt
        alpha = (omega - w0[e]) * idt
        Je = J[e]
        Je[:, :] = 0.0
        w = sw[e]
        val, d0 = _interval(acc, -acc_max[e], acc_max[e], eps)
        r[2 * e] = val * w[0]
        g = d0 * idt
        q = w[0]
        Je[0, 0], Je[0, 1], Je[0, 2] = -g * gx * q, -g * gy * q, g * gth * q
        Je[0, 3], Je[0, 4], Je[0, 6] = g * gx * q, g * gy * q, (g * gdt - d0 * acc * idt) * q
        val, d1 = _interval(alpha, -alpha_max[e], alpha_max[e], eps)
        r[2 * e + 1] = val * w[1]
        j5 = d1 * idt * idt
        q = w[1]
        Je[1, 5], Je[1, 2] = j5 * q, -j5 * q
        Je[1, 6] = (-j5 * omega - d1 * alpha * idt) * q


@numba.njit(**_JIT)
def via_point(z, index, sw, points, r, J):
    """edge_via_point: R = 1, K = 3 ([x, y, th])."""
    for e in range(index.shape[0]):
        ix = index[e]
        dx, dy = z[ix[0]] - points[e, 0], z[ix[1]] - points[e, 1]
        dist = math.hypot(dx, dy)
        inv = _inverse(dist)
        q = sw[e, 0]
        r[e] = dist * q
        J[e, 0, 0], J[e, 0, 1], J[e, 0, 2] = dx * inv * q, dy * inv * q, 0.0


@numba.njit(**_JIT)
def obstacle(z, index, sw, points, radius, min_dist, eps, r, J):
    """edge_obstacle: R = 1, K = 3 ([x, y, th])."""
    for e in range(index.shape[0]):
        ix = index[e]
        dx, dy = z[ix[0]] - points[e, 0], z[ix[1]] - points[e, 1]
        dist = math.hypot(dx, dy)
        val, d = _from_below(dist - radius[e], min_dist, eps)
        g = d * _inverse(dist)
        q = sw[e, 0]
        r[e] = val * q
        J[e, 0, 0], J[e, 0, 1], J[e, 0, 2] = g * dx * q, g * dy * q, 0.0


@numba.njit(**_JIT)
def safety(z, index, sw, radius, min_dist, eps, r, J):
    """edge_safety: R = 1, K = 6 ([x1, y1, th1, x2, y2, th2])."""
    for e in range(index.shape[0]):
        ix = index[e]
        dx, dy = z[ix[0]] - z[ix[3]], z[ix[1]] - z[ix[4]]
        dist = math.hypot(dx, dy)
        u = min_dist[e] + eps - (dist - radius[e])  # bound_from_below_quad
        if u > 0:
            val, d = u * u + u, -(2.0 * u + 1.0)
        else:
            val, d = 0.0, 0.0
        g = d * _inverse(dist)
        q = sw[e, 0]
        r[e] = val * q
        j0, j1 = g * dx * q, g * dy * q
        J[e, 0, 0], J[e, 0, 1], J[e, 0, 2] = j0, j1, 0.0
        J[e, 0, 3], J[e, 0, 4], J[e, 0, 5] = -j0, -j1, 0.0


@numba.njit(**_JIT)
def relative_velocity(z, index, sw, threshold, eps, r, J):
    """edge_relative_velocity: R = 1, K = 14 (robot [x1, y1, th1, x2, y2, th2, dT], human the same)."""
    for e in range(index.shape[0]):
        ix = index[e]
        idr, idh = 1.0 / z[ix[6]], 1.0 / z[ix[13]]
        vrx, vry = (z[ix[3]] - z[ix[0]]) * idr, (z[ix[4]] - z[ix[1]]) * idr
        vhx, vhy = (z[ix[10]] - z[ix[7]]) * idh, (z[ix[11]] - z[ix[8]]) * idh
        ddx, ddy = z[ix[7]] - z[ix[0]], z[ix[8]] - z[ix[1]]
        n = math.hypot(ddx, ddy)
        speed = math.hypot(vrx, vry)
        ispeed = _inverse(speed)
        m = (vrx - vhx) * ddx + (vry - vhy) * ddy
        w = 1.0 if m > 0 else 0.0
        nn = max(n, 1e-9)
        c = (max(m, 0.0) + speed + 1.0) / nn
        gvx, gvy = w * ddx + vrx * ispeed, w * ddy + vry * ispeed
        ghx, ghy = -w * ddx, -w * ddy
        gdx, gdy = w * (vrx - vhx), w * (vry - vhy)
        inv = _inverse(n)
        ndx, ndy = c * ddx * inv, c * ddy * inv
        val, de = _from_above(c, threshold, eps)
        k = de / nn
        q = sw[e, 0]
        r[e] = val * q
        Je = J[e, 0]
        j3, j4 = k * gvx * idr, k * gvy * idr
        j10, j11 = k * ghx * idh, k * ghy * idh
        Je[3], Je[4] = j3 * q, j4 * q
        Je[0], Je[1] = (-j3 - k * (gdx - ndx)) * q, (-j4 - k * (gdy - ndy)) * q
        Je[2], Je[5] = 0.0, 0.0
        Je[6] = -k * (gvx * vrx + gvy * vry) * idr * q
        Je[10], Je[11] = j10 * q, j11 * q
        Je[7], Je[8] = (-j10 + k * (gdx - ndx)) * q, (-j11 + k * (gdy - ndy)) * q
        Je[9], Je[12] = 0.0, 0.0
        Je[13] = -k * (ghx * vhx + ghy * vhy) * idh * q


@numba.njit(**_JIT)
def visibility(z, index, sw, fov, threshold, eps, r, J):
    """edge_visibility: R = 1, K = 6 (robot [x, y, th], human [x, y, th])."""
    for e in range(index.shape[0]):
        ix = index[e]
        ddx, ddy = z[ix[3]] - z[ix[0]], z[ix[4]] - z[ix[1]]
        ch, sh = math.cos(z[ix[5]]), math.sin(z[ix[5]])
        d2 = ddx * ddx + ddy * ddy
        cos_psi = min(max(-(ch * ddx + sh * ddy) / max(math.sqrt(d2), 1e-12), -1.0), 1.0)
        behind = math.acos(cos_psi) >= fov and ch * math.cos(z[ix[2]]) + sh * math.sin(z[ix[2]]) >= 0
        c = 5.0 * math.exp(-LN2 * d2) if behind else 0.0
        val, de = _from_above(c, threshold, eps)
        g = -2.0 * LN2 * de * c
        q = sw[e, 0]
        r[e] = val * q
        j3, j4 = g * ddx * q, g * ddy * q
        J[e, 0, 3], J[e, 0, 4], J[e, 0, 5] = j3, j4, 0.0
        J[e, 0, 0], J[e, 0, 1], J[e, 0, 2] = -j3, -j4, 0.0


@numba.njit(**_JIT)
def accumulate_normal(J, r, hpos, gpos, pk, pl, ab, g):
    """Adds one term's J^T J (upper triangle pairs (pk, pl) of each edge, at flat positions hpos (E, P) of the
    banded storage `ab`) and J^T r (at gpos (E, K) of g) in place. J (E, R, K), r (E * R,).

    The sums run over the residual components in order, as J_e^T J_e written out does, but skip the components
    whose Jacobian row is all zero (an inactive penalty, a zero weight), and the edges with no other: they add
    exact zeros (r * 0 is 0 for a finite r; a non-finite one is kept), so the sums are the same bits."""
    E, R, K = J.shape
    P = pk.shape[0]
    rows = np.empty(R, np.int64)
    for e in range(E):
        Je = J[e]
        m = 0
        for c in range(R):
            keep = not math.isfinite(r[e * R + c])
            for k in range(K):
                if keep or Je[c, k] != 0.0:
                    keep = True
                    break
            if keep:
                rows[m] = c
                m += 1
        if m == 0:
            continue
        for p in range(P):
            k, l = pk[p], pl[p]
            s = 0.0
            for q in range(m):
                s += Je[rows[q], k] * Je[rows[q], l]
            ab[hpos[e, p]] += s
        for k in range(K):
            s = 0.0
            for q in range(m):
                s += r[e * R + rows[q]] * Je[rows[q], k]
            g[gpos[e, k]] += s


@numba.njit(**_JIT)
def pair_bandwidth(position, index, pk, pl):
    """The largest |position[a] - position[b]| over the entry pairs (pk, pl) of the edges index (E, K) whose both
    entries are free (position >= 0); 0 when none."""
    u = 0
    for e in range(index.shape[0]):
        for p in range(pk.shape[0]):
            a, b = position[index[e, pk[p]]], position[index[e, pl[p]]]
            if a >= 0 and b >= 0:
                u = max(u, abs(a - b))
    return u


@numba.njit(**_JIT)
def pair_positions(position, index, pk, pl, u, dump, out):
    """out (E, P): the flat position in Fortran-ordered upper banded storage (bandwidth u) of H[i, j], i <= j the
    banded positions of each edge's entry pair (pk, pl), or `dump` when either entry is fixed."""
    for e in range(index.shape[0]):
        for p in range(pk.shape[0]):
            a, b = position[index[e, pk[p]]], position[index[e, pl[p]]]
            if a >= 0 and b >= 0:
                lo, hi = min(a, b), max(a, b)
                out[e, p] = hi * (u + 1) + u + lo - hi
            else:
                out[e, p] = dump

"""The edges of a (human-aware) time-elastic band as residuals with analytic Jacobians, and the sparse
least-squares problem they make (used by planner "cohan", `cohan.py`).

A band is poses (x, y, theta) and the time steps dT between them. All bands of one problem live in one flat
state vector z (fixed values included: start and goal poses); the free entries of z are the optimiser's x.
An edge type is a function of the gathered values v (E, K) (E edges, each reading K entries of z, in the order
its docstring gives) and constants, returning the residual e (E, R) and its Jacobian de/dv (E, R, K). The
problem weighs residual component r by sqrt(w_r), so that the sum of squared residuals is TEB's cost
sum_edges e^T Omega e with Omega = diag(w) (g2o's chi2).

The edges and penalties are those of TEB / CoHAN's `hateb_local_planner` (`g2o_types/*.h`, `penalties.h`),
written anew in numpy. Where TEB takes an absolute value whose square is smooth (the non-holonomic edge) the
signed value is used: the cost is the same and its derivative exists at zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse

LN2 = float(np.log(2.0))

# --- TEB's penalties (penalties.h), vectorised: (value, d value / d var) ----------------------------------------


def bound_to_interval(var: np.ndarray, lo, hi, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """penaltyBoundToInterval(var, lo, hi, eps): lo + eps - var below, var - (hi - eps) above, 0 in between
    (lo, hi scalars or arrays like var, lo + eps < hi - eps)."""
    below, above = lo + eps - var, var - (hi - eps)
    return np.maximum(below, 0.0) + np.maximum(above, 0.0), (above > 0).astype(np.float64) - (below > 0)


def bound_from_below(var: np.ndarray, a: float, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """penaltyBoundFromBelow: a + eps - var when var < a + eps, else 0."""
    active = var < a + eps
    return np.where(active, a + eps - var, 0.0), np.where(active, -1.0, 0.0)


def bound_from_above(var: np.ndarray, a: float, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """penaltyBoundFromAbove: var - (a - eps) when var > a - eps, else 0."""
    active = var > a - eps
    return np.where(active, var - (a - eps), 0.0), np.where(active, 1.0, 0.0)


def bound_from_below_quad(var: np.ndarray, a: float, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """penaltyBoundFromBelowQuad (CoHAN's safety edges): u^2 + u with u = a + eps - var when u > 0, else 0."""
    u = a + eps - var
    active = u > 0
    return np.where(active, u * u + u, 0.0), np.where(active, -(2.0 * u + 1.0), 0.0)


def wrap(a: np.ndarray) -> np.ndarray:
    """g2o::normalize_theta: angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def _norm(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|d| (E,) and its gradient d / |d| (E, 2) of vectors d (E, 2); gradient 0 at d = 0."""
    n = np.sqrt((d * d).sum(-1))
    return n, d / np.where(n > 1e-12, n, 1.0)[:, None] * (n > 1e-12)[:, None]


def signed_speed(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TEB's translational velocity of a segment: |ds| / dT * fast_sigmoid(100 ds . (cos th1, sin th1)),
    with fast_sigmoid(z) = z / (1 + |z|) (the direction of travel, smooth through zero).

    v (E, 7) = [x1, y1, th1, x2, y2, th2, dT] -> speed (E,), gradient (E, 7)."""
    d = v[:, 3:5] - v[:, 0:2]  # (E, 2)
    dt = v[:, 6]
    c, s = np.cos(v[:, 2]), np.sin(v[:, 2])
    dist, ddist = _norm(d)
    z = 100.0 * (d[:, 0] * c + d[:, 1] * s)
    sig, dsig = z / (1.0 + np.abs(z)), 1.0 / (1.0 + np.abs(z)) ** 2
    speed = dist / dt * sig
    g = np.zeros((len(v), 7))
    gx = ddist[:, 0] / dt * sig + dist / dt * dsig * 100.0 * c  # d speed / d x2
    gy = ddist[:, 1] / dt * sig + dist / dt * dsig * 100.0 * s
    g[:, 3], g[:, 4], g[:, 0], g[:, 1] = gx, gy, -gx, -gy
    g[:, 2] = dist / dt * dsig * 100.0 * (-d[:, 0] * s + d[:, 1] * c)
    g[:, 6] = -speed / dt
    return speed, g


# --- edges ------------------------------------------------------------------------------------------------------


def edge_velocity(v: np.ndarray, v_max: float, v_back: float, w_max: float, eps: float):
    """EdgeVelocity. v (E, 7) = [x1, y1, th1, x2, y2, th2, dT]; e (E, 2): the translational speed outside
    [-v_back, v_max] and the turn rate wrap(th2 - th1) / dT outside [-w_max, w_max] (TEB's epsilon inside)."""
    speed, g = signed_speed(v)
    e0, d0 = bound_to_interval(speed, -v_back, v_max, eps)
    dt = v[:, 6]
    omega = wrap(v[:, 5] - v[:, 2]) / dt
    e1, d1 = bound_to_interval(omega, -w_max, w_max, eps)
    J = np.zeros((len(v), 2, 7))
    J[:, 0] = d0[:, None] * g
    J[:, 1, 5], J[:, 1, 2], J[:, 1, 6] = d1 / dt, -d1 / dt, -d1 * omega / dt
    return np.stack([e0, e1], 1), J


def edge_nominal_velocity(v: np.ndarray, nominal):
    """EdgeVelocityAgent's third component (use_agent_elastic_vel, on by default): a human band's speed near
    their nominal (measured) speed. v (E, 7) = [x1, y1, th1, x2, y2, th2, dT]; e = speed - nominal (TEB: its
    absolute value, the same squared)."""
    speed, g = signed_speed(v)
    return (speed - nominal)[:, None], g[:, None, :]


def edge_acceleration(v: np.ndarray, acc_max: float, alpha_max: float, eps: float):
    """EdgeAcceleration. v (E, 11) = [x1, y1, th1, x2, y2, th2, x3, y3, th3, dT1, dT2]; e (E, 2): the
    translational and rotational acceleration 2 (v2 - v1) / (dT1 + dT2) outside +-acc_max, +-alpha_max."""
    E = len(v)
    s1, g1 = signed_speed(v[:, [0, 1, 2, 3, 4, 5, 9]])
    s2, g2 = signed_speed(v[:, [3, 4, 5, 6, 7, 8, 10]])
    total = v[:, 9] + v[:, 10]
    acc = 2.0 * (s2 - s1) / total
    dacc = np.zeros((E, 11))
    dacc[:, [0, 1, 2, 3, 4, 5, 9]] -= 2.0 * g1 / total[:, None]
    dacc[:, [3, 4, 5, 6, 7, 8, 10]] += 2.0 * g2 / total[:, None]
    dacc[:, 9] -= acc / total
    dacc[:, 10] -= acc / total
    w1, w2 = wrap(v[:, 5] - v[:, 2]) / v[:, 9], wrap(v[:, 8] - v[:, 5]) / v[:, 10]
    alpha = 2.0 * (w2 - w1) / total
    dalpha = np.zeros((E, 11))
    dalpha[:, 2] = 2.0 / total / v[:, 9]
    dalpha[:, 5] = 2.0 / total * (-1.0 / v[:, 9] - 1.0 / v[:, 10])
    dalpha[:, 8] = 2.0 / total / v[:, 10]
    dalpha[:, 9] = 2.0 / total * (w1 / v[:, 9]) - alpha / total
    dalpha[:, 10] = 2.0 / total * (-w2 / v[:, 10]) - alpha / total
    e0, d0 = bound_to_interval(acc, -acc_max, acc_max, eps)
    e1, d1 = bound_to_interval(alpha, -alpha_max, alpha_max, eps)
    return np.stack([e0, e1], 1), np.stack([d0[:, None] * dacc, d1[:, None] * dalpha], 1)


def edge_acceleration_start(v: np.ndarray, v0: float, w0: float, acc_max: float, alpha_max: float, eps: float):
    """EdgeAccelerationStart. v (E, 7) = [x1, y1, th1, x2, y2, th2, dT]; the measured start velocity (v0, w0);
    e (E, 2): (speed - v0) / dT and (turn rate - w0) / dT outside +-acc_max, +-alpha_max."""
    speed, g = signed_speed(v)
    dt = v[:, 6]
    acc = (speed - v0) / dt
    dacc = g / dt[:, None]
    dacc[:, 6] -= acc / dt
    omega = wrap(v[:, 5] - v[:, 2]) / dt
    alpha = (omega - w0) / dt
    dalpha = np.zeros_like(dacc)
    dalpha[:, 5], dalpha[:, 2] = 1.0 / dt**2, -1.0 / dt**2
    dalpha[:, 6] = -omega / dt**2 - alpha / dt
    e0, d0 = bound_to_interval(acc, -acc_max, acc_max, eps)
    e1, d1 = bound_to_interval(alpha, -alpha_max, alpha_max, eps)
    return np.stack([e0, e1], 1), np.stack([d0[:, None] * dacc, d1[:, None] * dalpha], 1)


def edge_time_optimal(v: np.ndarray):
    """EdgeTimeOptimal. v (E, 1) = [dT]; e = dT."""
    return v.copy(), np.ones((len(v), 1, 1))


def edge_shortest_path(v: np.ndarray):
    """EdgeShortestPath. v (E, 6) = [x1, y1, th1, x2, y2, th2]; e = |p2 - p1|."""
    dist, g = _norm(v[:, 3:5] - v[:, 0:2])
    J = np.zeros((len(v), 1, 6))
    J[:, 0, 3:5], J[:, 0, 0:2] = g, -g
    return dist[:, None], J


def edge_via_point(v: np.ndarray, points: np.ndarray):
    """EdgeViaPoint. v (E, 3) = [x, y, th]; points (E, 2) the via-points; e = |p - via|."""
    dist, g = _norm(v[:, 0:2] - points)
    J = np.zeros((len(v), 1, 3))
    J[:, 0, 0:2] = g
    return dist[:, None], J


def edge_kinematics(v: np.ndarray):
    """EdgeKinematicsDiffDrive. v (E, 6) = [x1, y1, th1, x2, y2, th2]; e (E, 2): the non-holonomic residual
    (cos th1 + cos th2) dy - (sin th1 + sin th2) dx (both headings tangent to one arc; TEB takes its absolute
    value), and the forward-drive penalty max(0, -ds . (cos th1, sin th1)) (TEB's epsilon 0)."""
    dx, dy = v[:, 3] - v[:, 0], v[:, 4] - v[:, 1]
    c1, s1, c2, s2 = np.cos(v[:, 2]), np.sin(v[:, 2]), np.cos(v[:, 5]), np.sin(v[:, 5])
    nh = (c1 + c2) * dy - (s1 + s2) * dx
    J = np.zeros((len(v), 2, 6))
    J[:, 0, 0], J[:, 0, 3] = s1 + s2, -(s1 + s2)
    J[:, 0, 1], J[:, 0, 4] = -(c1 + c2), c1 + c2
    J[:, 0, 2], J[:, 0, 5] = -s1 * dy - c1 * dx, -s2 * dy - c2 * dx
    along = dx * c1 + dy * s1
    fwd, dfwd = bound_from_below(along, 0.0, 0.0)
    J[:, 1, 3], J[:, 1, 4], J[:, 1, 0], J[:, 1, 1] = dfwd * c1, dfwd * s1, -dfwd * c1, -dfwd * s1
    J[:, 1, 2] = dfwd * (-dx * s1 + dy * c1)
    return np.stack([nh, fwd], 1), J


def edge_obstacle(v: np.ndarray, points: np.ndarray, radius: float, min_dist: float, eps: float):
    """EdgeObstacle / EdgeDynamicObstacle with a circular footprint. v (E, 3) = [x, y, th]; points (E, 2) the
    obstacle (a LiDAR point, or a person's predicted centre with `radius` = footprint + their radius);
    e = penaltyBoundFromBelow(|p - o| - radius, min_dist, eps)."""
    dist, g = _norm(v[:, 0:2] - points)
    e, d = bound_from_below(dist - radius, min_dist, eps)
    J = np.zeros((len(v), 1, 3))
    J[:, 0, 0:2] = d[:, None] * g
    return e[:, None], J


def edge_safety(v: np.ndarray, radius: float, min_dist: float, eps: float):
    """EdgeAgentRobotSafety / EdgeAgentAgentSafety. v (E, 6) = [x1, y1, th1, x2, y2, th2] (two bands' poses of
    one index); e = penaltyBoundFromBelowQuad(|p1 - p2| - radius, min_dist, eps) (radius: the two bodies)."""
    dist, g = _norm(v[:, 0:2] - v[:, 3:5])
    e, d = bound_from_below_quad(dist - radius, min_dist, eps)
    J = np.zeros((len(v), 1, 6))
    J[:, 0, 0:2], J[:, 0, 3:5] = d[:, None] * g, -d[:, None] * g
    return e[:, None], J


def edge_relative_velocity(v: np.ndarray, threshold: float, eps: float):
    """EdgeAgentRobotRelVelocity. v (E, 14) = [robot x1, y1, th1, x2, y2, th2, dT, human x1, y1, th1, x2, y2,
    th2, dT]; c = (max((v_r - v_h) . d, 0) + |v_r| + 1) / |d| with d the robot-to-human vector at the first
    poses; e = penaltyBoundFromAbove(c, threshold, eps)."""
    E = len(v)
    dtr, dth = v[:, 6], v[:, 13]
    vr = (v[:, 3:5] - v[:, 0:2]) / dtr[:, None]  # (E, 2)
    vh = (v[:, 10:12] - v[:, 7:9]) / dth[:, None]
    d = v[:, 7:9] - v[:, 0:2]
    n, dn = _norm(d)
    speed, dspeed = _norm(vr)
    m = ((vr - vh) * d).sum(1)
    pos = m > 0
    c = (np.maximum(m, 0.0) + speed + 1.0) / np.maximum(n, 1e-9)
    # d vr / d (robot p1, p2, dT) and d vh / d (human p1, p2, dT); d / d (robot p1, human p1)
    dnum = np.zeros((E, 14))
    w = np.where(pos, 1.0, 0.0)[:, None]
    # through m: d . dvr - d . dvh + (vr - vh) . dd
    gm_vr, gm_vh, gm_d = d * w, -d * w, (vr - vh) * w
    g_vr = gm_vr + dspeed  # d num / d vr
    dnum[:, 3:5] += g_vr / dtr[:, None]
    dnum[:, 0:2] -= g_vr / dtr[:, None]
    dnum[:, 6] -= (g_vr * vr).sum(1) / dtr
    dnum[:, 10:12] += gm_vh / dth[:, None]
    dnum[:, 7:9] -= gm_vh / dth[:, None]
    dnum[:, 13] -= (gm_vh * vh).sum(1) / dth
    dnum[:, 7:9] += gm_d
    dnum[:, 0:2] -= gm_d
    dnvec = np.zeros((E, 14))
    dnvec[:, 7:9], dnvec[:, 0:2] = dn, -dn
    dc = (dnum - c[:, None] * dnvec) / np.maximum(n, 1e-9)[:, None]
    e, de = bound_from_above(c, threshold, eps)
    return e[:, None], (de[:, None] * dc)[:, None, :]


def edge_visibility(v: np.ndarray, fov: float, threshold: float, eps: float):
    """EdgeAgentRobotVisibility. v (E, 6) = [robot x, y, th, human x, y, th]; where the robot lies outside the
    human's field of view (angle between the human's heading and the human-to-robot direction >= fov rad) and
    the two headings agree (dot >= 0): c = 5 * 2^(-dx^2) * 2^(-dy^2) with (dx, dy) = human - robot in the
    frame's axes (as CoHAN writes it), else 0; e = penaltyBoundFromAbove(c, threshold, eps). The switch is
    piecewise constant, so c depends on the positions only."""
    d = v[:, 3:5] - v[:, 0:2]  # robot to human
    look = np.stack([np.cos(v[:, 5]), np.sin(v[:, 5])], 1)
    robot_look = np.stack([np.cos(v[:, 2]), np.sin(v[:, 2])], 1)
    n = np.sqrt((d * d).sum(1))
    cos_psi = np.clip((look * -d).sum(1) / np.maximum(n, 1e-12), -1.0, 1.0)
    behind = (np.arccos(cos_psi) >= fov) & ((look * robot_look).sum(1) >= 0)
    c = np.where(behind, 5.0 * np.exp(-LN2 * (d * d).sum(1)), 0.0)
    gc = -2.0 * LN2 * c[:, None] * d  # d c / d (human - robot)
    e, de = bound_from_above(c, threshold, eps)
    J = np.zeros((len(v), 1, 6))
    J[:, 0, 3:5], J[:, 0, 0:2] = de[:, None] * gc, -de[:, None] * gc
    return e[:, None], J


# --- the problem ------------------------------------------------------------------------------------------------


@dataclass
class Term:
    """One set of edges of one type: the function of the gathered values, the indices into z (E, K), the
    weight of each residual component (R,) or of each edge's (E, R), and the constants the function takes
    (scalars, or arrays with one entry per edge)."""

    name: str
    fn: Callable
    index: np.ndarray
    weights: np.ndarray
    kwargs: dict


class Problem:
    """The sparse least-squares problem of a set of terms over the state z, free where `free` (bool, len z).

    residuals(x) (M,) and jacobian(x) (M, n free) sparse CSR; sum residuals^2 = TEB's cost."""

    def __init__(self, z: np.ndarray, free: np.ndarray, terms: list[Term]):
        self.z = np.asarray(z, np.float64).copy()
        self.free = np.flatnonzero(free)
        column = np.full(len(z), -1)
        column[self.free] = np.arange(len(self.free))
        self.terms = [t for t in terms if len(t.index)]
        rows, cols, self._keep, self.sizes = [], [], [], {}
        offset = 0
        for t in self.terms:
            E, K = t.index.shape
            t.weights = np.broadcast_to(np.asarray(t.weights, np.float64), (E, np.shape(t.weights)[-1]))  # (E, R)
            R = t.weights.shape[1]
            row = offset + np.arange(E * R).reshape(E, R)  # (E, R)
            r = np.broadcast_to(row[:, :, None], (E, R, K)).ravel()
            c = np.broadcast_to(column[t.index][:, None, :], (E, R, K)).ravel()
            keep = c >= 0
            rows.append(r[keep])
            cols.append(c[keep])
            self._keep.append(keep)
            self.sizes[t.name] = self.sizes.get(t.name, 0) + E * R
            offset += E * R
        self.num_residuals = offset
        self._rows = np.concatenate(rows) if rows else np.zeros(0, int)
        self._cols = np.concatenate(cols) if cols else np.zeros(0, int)
        shape = (offset, len(self.free))
        order = scipy.sparse.coo_matrix((np.arange(1.0, len(self._rows) + 1), (self._rows, self._cols)), shape).tocsr()
        self._perm = order.data.astype(np.int64) - 1  # CSR position -> entry (no duplicates: one edge, one row)
        self._indices, self._indptr, self._shape = order.indices, order.indptr, shape
        self.sparsity = scipy.sparse.csr_matrix((np.ones(len(self._perm)), self._indices, self._indptr), shape)
        self._cache_x: np.ndarray | None = None
        self._cache: tuple | None = None

    def state(self, x: np.ndarray) -> np.ndarray:
        z = self.z.copy()
        z[self.free] = x
        return z

    def _evaluate(self, x: np.ndarray):
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache
        z = self.state(x)
        res, data = [], []
        for t, keep in zip(self.terms, self._keep):
            e, J = t.fn(z[t.index], **t.kwargs)
            sw = np.sqrt(t.weights)
            res.append((e * sw).ravel())
            data.append((J * sw[:, :, None]).ravel()[keep])
        self._cache_x, self._cache = x.copy(), (np.concatenate(res) if res else np.zeros(0),
                                                np.concatenate(data) if data else np.zeros(0))
        return self._cache

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return self._evaluate(x)[0]

    def jacobian(self, x: np.ndarray) -> scipy.sparse.csr_matrix:
        data = self._evaluate(x)[1]
        return scipy.sparse.csr_matrix((data[self._perm], self._indices.copy(), self._indptr.copy()), self._shape)

    def costs(self, x: np.ndarray) -> dict[str, float]:
        """TEB's cost per edge type: sum of w e^2 over its edges."""
        r = self.residuals(x)
        out, offset = {}, 0
        for t in self.terms:
            n = t.weights.size
            out[t.name] = out.get(t.name, 0.0) + float((r[offset:offset + n] ** 2).sum())
            offset += n
        return out


def levenberg_marquardt(problem: Problem, x0: np.ndarray, lower: np.ndarray, iterations: int,
                        max_trials: int = 10) -> tuple[np.ndarray, dict]:
    """g2o's OptimizationAlgorithmLevenberg on `problem`: `iterations` iterations, each solving
    (J^T J + lambda I) dx = -J^T r (sparse LU) and retrying with a larger lambda (x nu, nu x 2) up to
    `max_trials` times until the cost falls; lambda starts at 1e-5 max diag(J^T J) and shrinks by
    max(1/3, 1 - (2 rho - 1)^3) after a good step. x stays >= lower (projected: the time steps' bound).

    Returns x and {"nfev": residual evaluations, "iterations": accepted steps, "cost": sum r^2}."""
    import scipy.sparse.linalg

    x = np.maximum(np.asarray(x0, np.float64), lower)
    r = problem.residuals(x)
    cost, nfev, accepted = float(r @ r), 1, 0
    lam, nu = None, 2.0
    n = len(x)
    if n == 0:
        return x, {"nfev": nfev, "iterations": 0, "cost": cost}
    eye = scipy.sparse.identity(n, format="csc")
    for _ in range(iterations):
        J = problem.jacobian(x)
        H = (J.T @ J).tocsc()
        g = J.T @ r
        if lam is None:
            lam = 1e-5 * float(H.diagonal().max() or 1.0)
        for _ in range(max_trials):
            try:
                step = scipy.sparse.linalg.spsolve(H + lam * eye, -g)
            except RuntimeError:  # singular: more damping
                step = np.full(n, np.nan)
            x_new = np.maximum(x + step, lower)
            if np.all(np.isfinite(x_new)):
                r_new = problem.residuals(x_new)
                nfev += 1
                cost_new = float(r_new @ r_new)
            else:
                cost_new = np.inf
            dx = x_new - x
            predicted = float(dx @ (lam * dx - g)) if np.all(np.isfinite(dx)) else 0.0  # model decrease (x2 / 2)
            rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
            if cost_new < cost and rho > 0:
                x, r, cost = x_new, r_new, cost_new
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                accepted += 1
                break
            lam *= nu
            nu *= 2.0
        else:
            break  # no step lowers the cost: converged (or stuck)
    return x, {"nfev": nfev, "iterations": accepted, "cost": cost}

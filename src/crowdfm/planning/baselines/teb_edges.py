"""The edges of a (human-aware) time-elastic band as residuals with analytic Jacobians, and the sparse
least-squares problem they make (used by planner "cohan", `cohan.py`).

A band is poses (x, y, theta) and the time steps dT between them. All bands of one problem live in one flat
state vector z (fixed values included: start and goal poses); the free entries of z are the optimiser's x.
An edge type is a function of the gathered values v (E, K) (E edges, each reading K entries of z, in the order
its docstring gives) and constants, returning the residual e (E, R) and its Jacobian de/dv (E, R, K). The
problem weighs residual component r by sqrt(w_r), so that the sum of squared residuals is TEB's cost
sum_edges e^T Omega e with Omega = diag(w) (g2o's chi2).

The edges and penalties are those of TEB / CoHAN's `hateb_local_planner` (`g2o_types/*.h`, `penalties.h`),
written anew in numpy. The edges on one segment of a band (velocity, nominal velocity, time-optimal, shortest
path, kinematics) are the components of one edge, `edge_segment`, which evaluates the segment's geometry once;
numpy's cost here is the number of calls, not their size, so each edge is written with few of them. Where TEB takes an absolute value whose square is smooth (the non-holonomic edge) the
signed value is used: the cost is the same and its derivative exists at zero.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.sparse

from crowdfm.planning.baselines import teb_kernels as tk

LN2 = float(np.log(2.0))
_PBSV = scipy.linalg.lapack.dpbsv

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


def _inverse(n: np.ndarray) -> np.ndarray:
    """1 / n, and 0 where n <= 1e-12 (a norm's gradient d / |d| is taken as 0 at d = 0)."""
    return np.divide(1.0, n, out=np.zeros_like(n), where=n > 1e-12)


class _Segments:
    """What TEB's edges on a segment share, for v (E, 7) = [x1, y1, th1, x2, y2, th2, dT] (each (E,)):
    ds = (dx, dy), its length and 1 / length, the headings' cos / sin, 1 / dT; the signed speed
    |ds| / dT * fast_sigmoid(100 ds . (cos th1, sin th1)) with fast_sigmoid(z) = z / (1 + |z|) (the direction
    of travel, smooth through zero) and its gradient (d / d x2, y2, th1, dT; d / d x1, y1 = -d / d x2, y2);
    the turn rate wrap(th2 - th1) / dT."""

    def __init__(self, v: np.ndarray):
        self.dx, self.dy = v[:, 3] - v[:, 0], v[:, 4] - v[:, 1]
        self.c1, self.s1 = np.cos(v[:, 2]), np.sin(v[:, 2])
        self.dist = np.hypot(self.dx, self.dy)
        self.inv = _inverse(self.dist)
        self.idt = 1.0 / v[:, 6]
        self.along = self.dx * self.c1 + self.dy * self.s1
        z = 100.0 * self.along
        a = 1.0 / (1.0 + np.abs(z))
        sig = z * a
        self.speed = self.dist * sig * self.idt
        k = 100.0 * self.dist * a * a * self.idt  # d speed / d along
        sg = sig * self.idt * self.inv  # d speed / d dist, over dist
        self.gx, self.gy = sg * self.dx + k * self.c1, sg * self.dy + k * self.s1
        self.gth = k * (self.dy * self.c1 - self.dx * self.s1)
        self.gdt = -self.speed * self.idt
        self.omega = wrap(v[:, 5] - v[:, 2]) * self.idt


def signed_speed(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TEB's translational velocity of a segment (`_Segments`). v (E, 7) = [x1, y1, th1, x2, y2, th2, dT] ->
    speed (E,), gradient (E, 7)."""
    s = _Segments(v)
    g = np.zeros((len(v), 7))
    g[:, 0], g[:, 1], g[:, 2], g[:, 3], g[:, 4], g[:, 6] = -s.gx, -s.gy, s.gth, s.gx, s.gy, s.gdt
    return s.speed, g


# --- edges ------------------------------------------------------------------------------------------------------

SEGMENT_COMPONENTS = ("velocity", "turn_rate", "nominal_velocity", "time_optimal", "shortest_path",
                      "kinematics_nh", "kinematics_forward")
"""the residual components of `edge_segment`, in order (a band's edge of weight 0 is absent from TEB's graph)"""


def edge_segment(v: np.ndarray, v_max, v_back, w_max, nominal, eps: float):
    """The TEB edges on one segment of a band, as the components of one edge (they read the same values: one
    evaluation of the segment's geometry serves them all). v (E, 7) = [x1, y1, th1, x2, y2, th2, dT];
    e (E, 7), J (E, 7, 7), components `SEGMENT_COMPONENTS`:
    - velocity, turn_rate (EdgeVelocity): the signed speed outside [-v_back, v_max], the turn rate
      wrap(th2 - th1) / dT outside [-w_max, w_max] (TEB's epsilon inside);
    - nominal_velocity (EdgeVelocityAgent's third component, use_agent_elastic_vel): speed - nominal (TEB: its
      absolute value, the same squared);
    - time_optimal (EdgeTimeOptimal): dT;
    - shortest_path (EdgeShortestPath): |p2 - p1|;
    - kinematics_nh, kinematics_forward (EdgeKinematicsDiffDrive): (cos th1 + cos th2) dy - (sin th1 + sin th2) dx
      (both headings tangent to one arc; TEB takes its absolute value, the same squared, smooth here at 0), and
      the forward-drive penalty max(0, -ds . (cos th1, sin th1)) (TEB's epsilon 0).
    v_max, v_back, w_max, nominal: scalars or (E,)."""
    s = _Segments(v)
    E = len(v)
    e, J = np.empty((E, 7)), np.zeros((E, 7, 7))
    e[:, 0], d0 = bound_to_interval(s.speed, -np.asarray(v_back), v_max, eps)
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = -d0 * s.gx, -d0 * s.gy, d0 * s.gth
    J[:, 0, 3], J[:, 0, 4], J[:, 0, 6] = d0 * s.gx, d0 * s.gy, d0 * s.gdt
    e[:, 1], d1 = bound_to_interval(s.omega, -np.asarray(w_max), w_max, eps)
    J[:, 1, 5] = d1 * s.idt
    J[:, 1, 2], J[:, 1, 6] = -J[:, 1, 5], -J[:, 1, 5] * s.omega
    e[:, 2] = s.speed - nominal
    J[:, 2, 0], J[:, 2, 1], J[:, 2, 2], J[:, 2, 3], J[:, 2, 4], J[:, 2, 6] = -s.gx, -s.gy, s.gth, s.gx, s.gy, s.gdt
    e[:, 3], J[:, 3, 6] = v[:, 6], 1.0
    e[:, 4] = s.dist
    J[:, 4, 3], J[:, 4, 4] = s.dx * s.inv, s.dy * s.inv
    J[:, 4, 0], J[:, 4, 1] = -J[:, 4, 3], -J[:, 4, 4]
    c2, s2 = np.cos(v[:, 5]), np.sin(v[:, 5])
    cc, ss = s.c1 + c2, s.s1 + s2
    e[:, 5] = cc * s.dy - ss * s.dx
    J[:, 5, 0], J[:, 5, 3], J[:, 5, 1], J[:, 5, 4] = ss, -ss, -cc, cc
    J[:, 5, 2], J[:, 5, 5] = -s.s1 * s.dy - s.c1 * s.dx, -s2 * s.dy - c2 * s.dx
    back = s.along < 0.0  # bound_from_below(along, 0, 0)
    e[:, 6] = np.where(back, -s.along, 0.0)
    f = -back.astype(np.float64)
    J[:, 6, 3], J[:, 6, 4], J[:, 6, 0], J[:, 6, 1] = f * s.c1, f * s.s1, -f * s.c1, -f * s.s1
    J[:, 6, 2] = f * (s.dy * s.c1 - s.dx * s.s1)
    return e, J


def edge_acceleration(v: np.ndarray, acc_max, alpha_max, eps: float):
    """EdgeAcceleration. v (E, 11) = [x1, y1, th1, x2, y2, th2, x3, y3, th3, dT1, dT2]; e (E, 2): the
    translational and rotational acceleration 2 (v2 - v1) / (dT1 + dT2) outside +-acc_max, +-alpha_max."""
    E = len(v)
    s = _Segments(np.concatenate([v[:, [0, 1, 2, 3, 4, 5, 9]], v[:, [3, 4, 5, 6, 7, 8, 10]]]))  # both segments
    a, b = slice(0, E), slice(E, 2 * E)
    f = 2.0 / (v[:, 9] + v[:, 10])  # 2 / T
    acc = f * (s.speed[b] - s.speed[a])
    alpha = f * (s.omega[b] - s.omega[a])
    J = np.zeros((E, 2, 11))
    e = np.empty((E, 2))
    e[:, 0], d0 = bound_to_interval(acc, -np.asarray(acc_max), acc_max, eps)
    g = d0 * f
    half = 0.5 * f  # 1 / T
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = g * s.gx[a], g * s.gy[a], -g * s.gth[a]
    J[:, 0, 3], J[:, 0, 4], J[:, 0, 5] = -g * (s.gx[a] + s.gx[b]), -g * (s.gy[a] + s.gy[b]), g * s.gth[b]
    J[:, 0, 6], J[:, 0, 7] = g * s.gx[b], g * s.gy[b]
    J[:, 0, 9] = -g * s.gdt[a] - d0 * acc * half
    J[:, 0, 10] = g * s.gdt[b] - d0 * acc * half
    e[:, 1], d1 = bound_to_interval(alpha, -np.asarray(alpha_max), alpha_max, eps)
    g = d1 * f
    J[:, 1, 2], J[:, 1, 8] = g * s.idt[a], g * s.idt[b]
    J[:, 1, 5] = -(J[:, 1, 2] + J[:, 1, 8])
    J[:, 1, 9] = g * s.omega[a] * s.idt[a] - d1 * alpha * half
    J[:, 1, 10] = -g * s.omega[b] * s.idt[b] - d1 * alpha * half
    return e, J


def edge_acceleration_start(v: np.ndarray, v0, w0, acc_max, alpha_max, eps: float):
    """EdgeAccelerationStart. v (E, 7) = [x1, y1, th1, x2, y2, th2, dT]; the measured start velocity (v0, w0);
    e (E, 2): (speed - v0) / dT and (turn rate - w0) / dT outside +-acc_max, +-alpha_max."""
    s = _Segments(v)
    E = len(v)
    acc = (s.speed - v0) * s.idt
    alpha = (s.omega - w0) * s.idt
    e, J = np.empty((E, 2)), np.zeros((E, 2, 7))
    e[:, 0], d0 = bound_to_interval(acc, -np.asarray(acc_max), acc_max, eps)
    g = d0 * s.idt
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = -g * s.gx, -g * s.gy, g * s.gth
    J[:, 0, 3], J[:, 0, 4], J[:, 0, 6] = g * s.gx, g * s.gy, g * s.gdt - d0 * acc * s.idt
    e[:, 1], d1 = bound_to_interval(alpha, -np.asarray(alpha_max), alpha_max, eps)
    J[:, 1, 5] = d1 * s.idt * s.idt
    J[:, 1, 2] = -J[:, 1, 5]
    J[:, 1, 6] = -J[:, 1, 5] * s.omega - d1 * alpha * s.idt
    return e, J


def edge_via_point(v: np.ndarray, points: np.ndarray):
    """EdgeViaPoint. v (E, 3) = [x, y, th]; points (E, 2) the via-points; e = |p - via|."""
    dx, dy = v[:, 0] - points[:, 0], v[:, 1] - points[:, 1]
    dist = np.hypot(dx, dy)
    inv = _inverse(dist)
    J = np.zeros((len(v), 1, 3))
    J[:, 0, 0], J[:, 0, 1] = dx * inv, dy * inv
    return dist[:, None], J


def edge_obstacle(v: np.ndarray, points: np.ndarray, radius, min_dist: float, eps: float):
    """EdgeObstacle / EdgeDynamicObstacle with a circular footprint. v (E, 3) = [x, y, th]; points (E, 2) the
    obstacle (a LiDAR point, or a person's predicted centre with `radius` = footprint + their radius);
    e = penaltyBoundFromBelow(|p - o| - radius, min_dist, eps)."""
    dx, dy = v[:, 0] - points[:, 0], v[:, 1] - points[:, 1]
    dist = np.hypot(dx, dy)
    e, d = bound_from_below(dist - radius, min_dist, eps)
    g = d * _inverse(dist)
    J = np.zeros((len(v), 1, 3))
    J[:, 0, 0], J[:, 0, 1] = g * dx, g * dy
    return e[:, None], J


def edge_safety(v: np.ndarray, radius, min_dist: float, eps: float):
    """EdgeAgentRobotSafety / EdgeAgentAgentSafety. v (E, 6) = [x1, y1, th1, x2, y2, th2] (two bands' poses of
    one index); e = penaltyBoundFromBelowQuad(|p1 - p2| - radius, min_dist, eps) (radius: the two bodies)."""
    dx, dy = v[:, 0] - v[:, 3], v[:, 1] - v[:, 4]
    dist = np.hypot(dx, dy)
    e, d = bound_from_below_quad(dist - radius, min_dist, eps)
    g = d * _inverse(dist)
    J = np.zeros((len(v), 1, 6))
    J[:, 0, 0], J[:, 0, 1] = g * dx, g * dy
    J[:, 0, 3], J[:, 0, 4] = -J[:, 0, 0], -J[:, 0, 1]
    return e[:, None], J


def edge_relative_velocity(v: np.ndarray, threshold: float, eps: float):
    """EdgeAgentRobotRelVelocity. v (E, 14) = [robot x1, y1, th1, x2, y2, th2, dT, human x1, y1, th1, x2, y2,
    th2, dT]; c = (max((v_r - v_h) . d, 0) + |v_r| + 1) / |d| with d the robot-to-human vector at the first
    poses; e = penaltyBoundFromAbove(c, threshold, eps)."""
    idr, idh = 1.0 / v[:, 6], 1.0 / v[:, 13]
    vrx, vry = (v[:, 3] - v[:, 0]) * idr, (v[:, 4] - v[:, 1]) * idr
    vhx, vhy = (v[:, 10] - v[:, 7]) * idh, (v[:, 11] - v[:, 8]) * idh
    ddx, ddy = v[:, 7] - v[:, 0], v[:, 8] - v[:, 1]
    n = np.hypot(ddx, ddy)
    speed = np.hypot(vrx, vry)
    ispeed = _inverse(speed)
    m = (vrx - vhx) * ddx + (vry - vhy) * ddy
    w = (m > 0).astype(np.float64)
    nn = np.maximum(n, 1e-9)
    c = (np.maximum(m, 0.0) + speed + 1.0) / nn
    # d num / d vr = w d + vr / |vr|, d num / d vh = -w d, d num / d d = w (vr - vh); d |d| / d d = d / |d|
    gvx, gvy = w * ddx + vrx * ispeed, w * ddy + vry * ispeed
    ghx, ghy = -w * ddx, -w * ddy
    gdx, gdy = w * (vrx - vhx), w * (vry - vhy)
    inv = _inverse(n)
    ndx, ndy = c * ddx * inv, c * ddy * inv  # c d|d| / d d
    e, de = bound_from_above(c, threshold, eps)
    k = de / nn
    J = np.zeros((len(v), 1, 14))
    J[:, 0, 3], J[:, 0, 4] = k * gvx * idr, k * gvy * idr
    J[:, 0, 0], J[:, 0, 1] = -J[:, 0, 3] - k * (gdx - ndx), -J[:, 0, 4] - k * (gdy - ndy)
    J[:, 0, 6] = -k * (gvx * vrx + gvy * vry) * idr
    J[:, 0, 10], J[:, 0, 11] = k * ghx * idh, k * ghy * idh
    J[:, 0, 7], J[:, 0, 8] = -J[:, 0, 10] + k * (gdx - ndx), -J[:, 0, 11] + k * (gdy - ndy)
    J[:, 0, 13] = -k * (ghx * vhx + ghy * vhy) * idh
    return e[:, None], J


def edge_visibility(v: np.ndarray, fov: float, threshold: float, eps: float):
    """EdgeAgentRobotVisibility. v (E, 6) = [robot x, y, th, human x, y, th]; where the robot lies outside the
    human's field of view (angle between the human's heading and the human-to-robot direction >= fov rad) and
    the two headings agree (dot >= 0): c = 5 * 2^(-dx^2) * 2^(-dy^2) with (dx, dy) = human - robot in the
    frame's axes (as CoHAN writes it), else 0; e = penaltyBoundFromAbove(c, threshold, eps). The switch is
    piecewise constant, so c depends on the positions only."""
    ddx, ddy = v[:, 3] - v[:, 0], v[:, 4] - v[:, 1]  # robot to human
    ch, sh = np.cos(v[:, 5]), np.sin(v[:, 5])
    d2 = ddx * ddx + ddy * ddy
    cos_psi = np.clip(-(ch * ddx + sh * ddy) / np.maximum(np.sqrt(d2), 1e-12), -1.0, 1.0)
    behind = (np.arccos(cos_psi) >= fov) & (ch * np.cos(v[:, 2]) + sh * np.sin(v[:, 2]) >= 0)
    c = np.where(behind, 5.0 * np.exp(-LN2 * d2), 0.0)
    e, de = bound_from_above(c, threshold, eps)
    g = -2.0 * LN2 * de * c  # d e / d (human - robot), over (dx, dy)
    J = np.zeros((len(v), 1, 6))
    J[:, 0, 3], J[:, 0, 4] = g * ddx, g * ddy
    J[:, 0, 0], J[:, 0, 1] = -J[:, 0, 3], -J[:, 0, 4]
    return e[:, None], J


KERNELS: dict[Callable, tuple[Callable, tuple[str, ...], tuple[str, ...]]] = {
    edge_segment: (tk.segment, ("v_max", "v_back", "w_max", "nominal"), ("eps",)),
    edge_acceleration: (tk.acceleration, ("acc_max", "alpha_max"), ("eps",)),
    edge_acceleration_start: (tk.acceleration_start, ("v0", "w0", "acc_max", "alpha_max"), ("eps",)),
    edge_via_point: (tk.via_point, ("points",), ()),
    edge_obstacle: (tk.obstacle, ("points", "radius"), ("min_dist", "eps")),
    edge_safety: (tk.safety, ("radius", "min_dist"), ("eps",)),
    edge_relative_velocity: (tk.relative_velocity, (), ("threshold", "eps")),
    edge_visibility: (tk.visibility, (), ("fov", "threshold", "eps")),
}
"""each edge function's compiled kernel (`teb_kernels`), its per-edge constants (broadcast to (E,), points to
(E, 2)) and its scalar constants, in the kernel's argument order"""

BACKENDS = ("numba", "numpy")


@functools.lru_cache(maxsize=None)
def _upper_pairs(K: int) -> tuple[np.ndarray, np.ndarray]:
    """np.triu_indices(K) as int64, read-only (shared by every problem)."""
    k, l = (a.astype(np.int64) for a in np.triu_indices(K))
    k.flags.writeable = l.flags.writeable = False
    return k, l


# --- the problem ------------------------------------------------------------------------------------------------


@dataclass
class Term:
    """One set of edges of one type: the function of the gathered values, the indices into z (E, K), the
    weight of each residual component (R,) or of each edge's (E, R), the constants the function takes
    (scalars, or arrays with one entry per edge), and the names of the R components where they are edges of
    their own in TEB (`Problem.costs` reports them apart; else the term's name)."""

    name: str
    fn: Callable
    index: np.ndarray
    weights: np.ndarray
    kwargs: dict
    components: tuple[str, ...] | None = None


class Problem:
    """The sparse least-squares problem of a set of terms over the state z, free where `free` (bool, len z).

    residuals(x) (M,) and jacobian(x) (M, n free) sparse CSR; sum residuals^2 = TEB's cost.

    The Levenberg-Marquardt solver uses `evaluate` (residuals and each term's weighted Jacobian blocks) and
    `normal_equations`: H = J^T J in LAPACK's upper banded storage and g = J^T r. H is banded once the free
    entries are ordered by `order` (a sort key per entry of z; the optimizer gives each pose and time step its
    index along the band, so that all bands interleave): every TEB edge reads poses at most two indices apart,
    which bounds the bandwidth (`bandwidth`) whatever the bands' lengths. H is assembled by one scatter of the
    edges' J_e^T J_e blocks into precomputed positions (the sparsity is fixed for the problem's life), and
    `solve` is a banded Cholesky solve: what g2o does with its sparse Cholesky, without the fill-in search.

    backend "numba" (default) evaluates the edges and assembles the normal equations with the compiled loops of
    `teb_kernels` (one call per term); "numpy" with the edge functions and a batched matmul + bincount (the
    reference: the same numbers to rounding)."""

    def __init__(self, z: np.ndarray, free: np.ndarray, terms: list[Term], order: np.ndarray | None = None,
                 backend: str = "numba"):
        if backend not in BACKENDS:
            raise ValueError(f"Problem: backend must be one of {BACKENDS}, got {backend!r}")
        self.backend = backend
        self.z = np.asarray(z, np.float64).copy()
        free = np.asarray(free, bool)
        self.free = np.flatnonzero(free)
        n = self.num_free = len(self.free)
        key = np.arange(len(self.z), dtype=np.float64) if order is None else np.asarray(order, np.float64)
        self._order = np.argsort(key[self.free], kind="stable")  # (n,) column at each banded position
        rank = np.empty(n, np.int64)
        rank[self._order] = np.arange(n)
        column = np.full(len(self.z), -1)
        column[self.free] = np.arange(n)
        position = np.full(len(self.z), -1, np.int64)
        position[self.free] = rank
        self.terms = [t for t in terms if len(t.index)]
        self.sizes: dict[str, int] = {}
        self._slices, self._sw, self._pairs, pairs, gcols = [], [], [], [], []
        self._kernels: list[tuple] = []  # per term: (kernel, its constants, upper-triangle pairs (k, l))
        offset, bandwidth = 0, 0
        for t in self.terms:
            E, K = t.index.shape
            t.weights = np.broadcast_to(np.asarray(t.weights, np.float64), (E, np.shape(t.weights)[-1]))  # (E, R)
            R = t.weights.shape[1]
            self._sw.append(np.sqrt(t.weights))
            self._slices.append(slice(offset, offset + E * R))
            self.sizes[t.name] = self.sizes.get(t.name, 0) + E * R
            offset += E * R
            if K > 1 and np.any(np.diff(np.sort(t.index, 1), axis=1) == 0):
                raise ValueError(f"Problem: an edge of term {t.name!r} reads one entry of z twice")
            k, l = _upper_pairs(K)  # each pair of an edge's entries once: its block J_e^T J_e is symmetric
            self._pairs.append(k * K + l)
            if backend == "numba":
                kernel, per_edge, scalars = KERNELS[t.fn]
                consts = tuple(np.ascontiguousarray(np.broadcast_to(np.asarray(t.kwargs[name], np.float64),
                                                                    (E, 2) if name == "points" else (E,)))
                               for name in per_edge) + tuple(float(t.kwargs[name]) for name in scalars)
                self._kernels.append((kernel, consts, k, l))
            index = np.ascontiguousarray(t.index, np.int64)
            bandwidth = max(bandwidth, int(tk.pair_bandwidth(position, index, k, l)))
            pairs.append((index, k, l))
            c = column[t.index]
            gcols.append(np.where(c >= 0, c, n).ravel())  # fixed entries into a dump slot
        self.num_residuals = offset
        self.bandwidth = bandwidth
        """u: H[i, j] = 0 for |i - j| > u in the banded order"""
        u, dump = bandwidth, (bandwidth + 1) * n
        # upper banded storage: H[i, j] (i <= j) at ab[u + i - j, j], ab in Fortran order (what LAPACK reads: no
        # copy), so the flat position is j (u + 1) + u + i - j
        hpos = []  # per term (E, P)
        for index, k, l in pairs:
            hpos.append(np.empty((len(index), len(k)), np.int64))
            tk.pair_positions(position, index, k, l, u, dump, hpos[-1])
        self._hpos_terms = hpos
        self._gpos_terms = [g.reshape(t.index.shape).astype(np.int64) for g, t in zip(gcols, self.terms)]  # (E, K)
        if backend == "numpy":  # bincount's positions, all terms at once
            self._hpos = np.concatenate([h.ravel() for h in hpos]) if pairs else np.zeros(0, np.int64)
            self._gpos = np.concatenate(gcols) if gcols else np.zeros(0, np.int64)
        self._column = column
        self._csr = None
        self._cache_x: np.ndarray | None = None
        self._cache: tuple | None = None

    def state(self, x: np.ndarray) -> np.ndarray:
        z = self.z.copy()
        z[self.free] = x
        return z

    def evaluate(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The weighted residuals r (M,) at x and each term's weighted Jacobian blocks sqrt(w) de/dv (E, R, K)."""
        z = self.state(x)
        r = np.empty(self.num_residuals)
        blocks = []
        if self.backend == "numba":
            for t, sw, sl, (kernel, consts, _, _) in zip(self.terms, self._sw, self._slices, self._kernels):
                J = np.empty((len(t.index), sw.shape[1], t.index.shape[1]))
                kernel(z, t.index, sw, *consts, r[sl], J)
                blocks.append(J)
            return r, blocks
        for t, sw, sl in zip(self.terms, self._sw, self._slices):
            e, J = t.fn(z[t.index], **t.kwargs)
            r[sl] = (e * sw).ravel()
            blocks.append(J * sw[:, :, None])
        return r, blocks

    def normal_equations(self, r: np.ndarray, blocks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """H = J^T J in upper banded storage ab (bandwidth + 1, n), Fortran order (banded order, diagonal in the
        last row) and g = J^T r (n,) (x's order), from `evaluate`'s output."""
        n = self.num_free
        if not blocks:
            return np.zeros((self.bandwidth + 1, n), order="F"), np.zeros(n)
        size = (self.bandwidth + 1) * n
        if self.backend == "numba":
            ab, g = np.zeros(size + 1), np.zeros(n + 1)  # the last entries: the fixed entries' dump slots
            for J, sl, hpos, gpos, (_, _, pk, pl) in zip(blocks, self._slices, self._hpos_terms, self._gpos_terms,
                                                        self._kernels):
                tk.accumulate_normal(J, r[sl], hpos, gpos, pk, pl, ab, g)
            return ab[:size].reshape(n, self.bandwidth + 1).T, g[:n]
        hh = np.concatenate([np.matmul(J.transpose(0, 2, 1), J).reshape(len(J), -1)[:, pairs].ravel()  # J_e^T J_e
                             for J, pairs in zip(blocks, self._pairs)])  # (E, K, K): its upper triangle (E, P)
        gg = np.concatenate([np.matmul(r[sl].reshape(J.shape[:2])[:, None, :], J).ravel()  # J_e^T r_e (E, 1, K)
                             for J, sl in zip(blocks, self._slices)])
        ab = np.bincount(self._hpos, weights=hh, minlength=size + 1)[:size].reshape(n, self.bandwidth + 1).T
        g = np.bincount(self._gpos, weights=gg, minlength=n + 1)[:n]
        return ab, g

    def solve(self, ab: np.ndarray, b: np.ndarray) -> np.ndarray:
        """x (n,) with H x = b for H positive definite in `normal_equations`' banded storage (overwritten);
        raises numpy.linalg.LinAlgError when H is not."""
        x = np.empty(self.num_free)
        if ab.shape[0] == 2:  # tridiagonal: solveh_banded's ptsv
            x[self._order] = scipy.linalg.solveh_banded(ab, b[self._order], overwrite_ab=True, check_finite=False)
            return x
        # LAPACK's banded Cholesky solve as solveh_banded calls it, without its wrapper's checks and copies
        _, sol, info = _PBSV(ab, b[self._order][:, None], lower=0, overwrite_ab=1, overwrite_b=1)
        if info > 0:
            raise np.linalg.LinAlgError(f"{info}th leading minor not positive definite")
        if info < 0:
            raise ValueError(f"illegal value in {-info}th argument of internal pbsv")
        x[self._order] = sol[:, 0]
        return x

    def _evaluate(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        if self._cache_x is None or not np.array_equal(x, self._cache_x):
            self._cache_x, self._cache = np.array(x, np.float64), self.evaluate(x)
        return self._cache

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return self._evaluate(x)[0]

    def _csr_structure(self):
        """(rows, cols, keep, CSR order) of the Jacobian's entries (E, R, K) per term, built on first use."""
        if self._csr is None:
            rows, cols, offset = [], [], 0
            for t in self.terms:
                E, K = t.index.shape
                R = t.weights.shape[1]
                rows.append(np.broadcast_to((offset + np.arange(E * R).reshape(E, R))[:, :, None], (E, R, K)).ravel())
                cols.append(np.broadcast_to(self._column[t.index][:, None, :], (E, R, K)).ravel())
                offset += E * R
            rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
            cols = np.concatenate(cols) if cols else np.zeros(0, np.int64)
            keep = cols >= 0
            shape = (self.num_residuals, self.num_free)
            order = scipy.sparse.coo_matrix((np.arange(1.0, keep.sum() + 1), (rows[keep], cols[keep])), shape).tocsr()
            self._csr = (keep, order.data.astype(np.int64) - 1, order.indices, order.indptr, shape)
        return self._csr

    @property
    def sparsity(self) -> scipy.sparse.csr_matrix:
        _, perm, indices, indptr, shape = self._csr_structure()
        return scipy.sparse.csr_matrix((np.ones(len(perm)), indices, indptr), shape)

    def jacobian(self, x: np.ndarray) -> scipy.sparse.csr_matrix:
        keep, perm, indices, indptr, shape = self._csr_structure()
        blocks = self._evaluate(x)[1]
        data = np.concatenate([J.ravel() for J in blocks])[keep] if blocks else np.zeros(0)
        return scipy.sparse.csr_matrix((data[perm], indices.copy(), indptr.copy()), shape)

    def costs(self, x: np.ndarray) -> dict[str, float]:
        """TEB's cost per edge type: sum of w e^2 over its edges."""
        r = self.residuals(x)
        out: dict[str, float] = {}
        for t, sl in zip(self.terms, self._slices):
            sq = (r[sl] ** 2).reshape(t.weights.shape).sum(0)  # (R,)
            for name, value in zip(t.components or (t.name,) * len(sq), sq):
                out[name] = out.get(name, 0.0) + float(value)
        return out


def levenberg_marquardt(problem: Problem, x0: np.ndarray, lower: np.ndarray, iterations: int,
                        max_trials: int = 10) -> tuple[np.ndarray, dict]:
    """g2o's OptimizationAlgorithmLevenberg on `problem`: `iterations` iterations, each solving
    (J^T J + lambda I) dx = -J^T r (`Problem.solve`, banded Cholesky) and retrying with a larger lambda
    (x nu, nu x 2) up to `max_trials` times until the cost falls; lambda starts at 1e-5 max diag(J^T J) and
    is scaled by max(1/3, 1 - (2 rho - 1)^3) after a good step. x stays >= lower (projected: the time steps'
    bound). Known difference: g2o's OptimizationAlgorithmLevenberg also caps that factor at 2/3
    (_goodStepUpperScale, so lambda always shrinks after a good step) and divides by the predicted decrease
    + 1e-3; with those, 32 iterations leave the empty corridor's last segments at 0.63-0.68 m/s (a cost of 0.831
    against 0.812 here) and a head-on scene at a lower cost (60 against 73): not adopted yet.
    The residuals and Jacobian of an accepted trial are those of the next iteration (one evaluation per trial).

    Returns x and {"nfev": residual evaluations, "iterations": accepted steps, "cost": sum r^2}."""
    x = np.maximum(np.asarray(x0, np.float64), lower)
    r, blocks = problem.evaluate(x)
    cost, nfev, accepted = float(r @ r), 1, 0
    lam, nu = None, 2.0
    n = len(x)
    if n == 0:
        return x, {"nfev": nfev, "iterations": 0, "cost": cost}
    for _ in range(iterations):
        ab, g = problem.normal_equations(r, blocks)
        if lam is None:
            lam = 1e-5 * float(ab[-1].max() or 1.0)  # the diagonal: the last row of the upper banded storage
        for _ in range(max_trials):
            damped = ab.copy(order="F")
            damped[-1] += lam
            try:
                step = problem.solve(damped, -g)
            except np.linalg.LinAlgError:  # not positive definite (rounding): more damping
                step = np.full(n, np.nan)
            x_new = np.maximum(x + step, lower)
            if np.all(np.isfinite(x_new)):
                r_new, blocks_new = problem.evaluate(x_new)
                nfev += 1
                cost_new = float(r_new @ r_new)
            else:
                cost_new = np.inf
            dx = x_new - x
            predicted = float(dx @ (lam * dx - g)) if np.all(np.isfinite(dx)) else 0.0  # model decrease (x2 / 2)
            rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
            if cost_new < cost and rho > 0:
                x, r, blocks, cost = x_new, r_new, blocks_new, cost_new
                # (g2o also caps this factor at 2/3 and adds 1e-3 to the predicted decrease: see the note above)
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                accepted += 1
                break
            lam *= nu
            nu *= 2.0
        else:
            break  # no step lowers the cost: converged (or stuck)
    return x, {"nfev": nfev, "iterations": accepted, "cost": cost}

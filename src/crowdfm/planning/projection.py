"""PRIEST projection (docs/ARCHITECTURE.md "PRIEST projection"), batched in torch over B samples.

For each candidate c_bar (Bernstein coefficients, ego frame) find a nearby trajectory c that meets the initial
state exactly and the obstacle, speed and acceleration constraints approximately:

    min_c 1/2 ||c - c_bar||^2   s.t.   A_eq c = b_eq                         (p, v, acc at t = 0; p(T) if not free_end)
        p(t_k) - o_j(t_k) = a_j d_jk (cos alpha_jk, sin alpha_jk),  d_jk >= 1       (outside circle j, radius a_j)
        v(t_k)   = d_vk (cos alpha_vk, sin alpha_vk),               d_vk <= v_max
        acc(t_k) = d_ak (cos alpha_ak, sin alpha_ak),               d_ak <= a_max

by PRIEST's alternating minimisation (an augmented Lagrangian with rho = 1): with alpha, d fixed, x and y
decouple into one equality-constrained quadratic program whose KKT matrix is fixed, so it is inverted once and
each c-update is one batched matmul; with c fixed, alpha and d have closed forms. Obstacles are circles
(PRIEST's ellipse with a = b = robot radius + body radius); then alpha = atan2(w_y, w_x) and
d = max(1, |w| / a), i.e. the target a d (cos alpha, sin alpha) is the offset w pushed out to the circle when
it lies inside. Likewise the velocity target is v scaled down to |v| <= v_max, and the same for acceleration.

Residual per candidate (PRIEST's "optimizer cost", after the last iteration):
    residual = ||r_o||_F + ||r_v||_F + ||r_a||_F
with r_o (O_active, N, 2) the position minus its obstacle target over every active slot and time, r_v (N, 2)
and r_a (N, 2) the velocity and acceleration minus their targets; ||.||_F is the square root of the sum of
squares over every element. It is zero exactly when all constraints hold at the N sample times.

Masked obstacle slots contribute nothing, exactly. Every slot has the same constraint matrix A_o = P, so the
quadratic term of the c-update is I + rho (m P^T P + Pdot^T Pdot + Pddot^T Pddot) where m is the number of
*active* slots of that sample. We invert the KKT matrix once for every m = 0 .. max_obstacles and pick the
inverse per sample; masked slots then have no row in Q, no target in q, no residual and no multiplier update.
(The alternative, keeping a fixed Q for all slots and setting a masked slot's target to the previous iterate,
leaves a proximal pull rho P^T P (c - c_prev) in the update, which changes the result after a finite number of
iterations: a fully masked set would then not behave as no obstacles.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.observation import Observation
from crowdfm.planning.kernels import alpha_d_step
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis


@dataclass(frozen=True)
class ProjectionConfig:
    """The numbers of the projection; defaults are CrowdSurfer's PRIEST configuration."""

    iterations: int = 13
    """alternating-minimisation iterations (c-update, alpha/d update, multiplier update)"""
    rho: float = 1.0
    """augmented-Lagrangian weight of the obstacle, velocity and acceleration constraints"""
    num_static: int = 20
    """number of nearest LiDAR points the projection keeps as obstacles"""
    num_dynamic: int = 10
    """number of tracked pedestrians the projection keeps as obstacles"""
    free_end: bool = True
    """True: only the initial position, velocity and acceleration are equality constraints; False: also the end"""

    def __post_init__(self):
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ConfigError(f"ProjectionConfig.iterations must be an integer >= 1, got {self.iterations!r}")
        if isinstance(self.rho, bool) or not (isinstance(self.rho, (int, float)) and np.isfinite(self.rho) and self.rho > 0):
            raise ConfigError(f"ProjectionConfig.rho must be a positive finite number, got {self.rho!r}")
        for name in ("num_static", "num_dynamic"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ConfigError(f"ProjectionConfig.{name} must be an integer >= 0, got {v!r}")

    @property
    def max_obstacles(self) -> int:
        """The most obstacle slots one call may pass."""
        return self.num_static + self.num_dynamic


def initial_state(obs: Observation) -> torch.Tensor:
    """The pinned initial state of every candidate of `obs`: (1, 3, 2) float32 position (the origin), velocity and
    acceleration, ego frame (the projection's `init`)."""
    return torch.as_tensor(np.stack([np.zeros(2), obs.velocity, obs.acceleration]), dtype=torch.float32)[None]


class Projection:
    """`Projection(config, basis, robot).project(coeffs, init, obstacles, mask, radii)`: see the module docstring.
    The speed and acceleration bounds are the robot's (`RobotSpec.v_max`, `a_max`)."""

    def __init__(self, config: ProjectionConfig = ProjectionConfig(), basis: BernsteinBasis = DEFAULT_BASIS,
                 robot: RobotSpec = RobotSpec()):
        self.config = config
        self.basis = basis
        self.robot = robot
        P, Pdot, Pddot = basis.P, basis.Pdot, basis.Pddot
        rows = [P[0], Pdot[0], Pddot[0]] + ([] if config.free_end else [P[-1]])
        A_eq = np.stack(rows)  # (E, n+1)
        n, e = basis.num_coeffs, A_eq.shape[0]
        base = np.eye(n) + config.rho * (Pdot.T @ Pdot + Pddot.T @ Pddot)
        kkt = np.zeros((config.max_obstacles + 1, n + e, n + e))
        for m in range(config.max_obstacles + 1):  # m = number of active obstacle slots
            kkt[m, :n, :n] = base + config.rho * m * (P.T @ P)
            kkt[m, :n, n:] = A_eq.T
            kkt[m, n:, :n] = A_eq
        kkt_inv = np.linalg.inv(kkt)  # (max_obstacles + 1, n+E, n+E), float64
        # The c-update in row-vector form, c = [rhs_c, b_eq] @ kkt_inv^T, split into its two blocks, and with
        # rhs_c = c_bar + lam + rho (c_prev G_m - Z) (G_m = M^T W_m M, W_m = diag(m, 1, 1): see project) the map
        # of the previous iterate folded in: c = (c_bar + lam - rho Z) @ K_m + b_eq @ E_m + c_prev @ H_m.
        K = kkt_inv[:, :n, :n].transpose(0, 2, 1)  # (m, n, n)
        E = kkt_inv[:, :n, n:].transpose(0, 2, 1)  # (m, E, n)
        m = np.arange(config.max_obstacles + 1)[:, None, None]
        G = (base - np.eye(n)) + config.rho * m * (P.T @ P)  # (m, n, n) = rho M^T W_m M
        self._linear = (K, E, G @ K)  # float64
        self._cache: dict = {}

    def _tensors(self, dtype, device):
        """Linear maps of the c-update and basis matrices as torch tensors (cached per dtype/device)."""
        key = (dtype, str(device))
        if key not in self._cache:
            as_t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
            b = self.basis
            MT = as_t(np.concatenate([b.P, b.Pdot, b.Pddot]).T.copy())  # (n, 3N): positions, velocities, accs
            N = b.num_samples
            bound = as_t(np.r_[np.full(N, self.robot.v_max), np.full(N, self.robot.a_max)])  # (2N,) speed, then acc bounds
            self._cache[key] = tuple(as_t(x) for x in self._linear) + (MT, as_t(b.times), bound)
        return self._cache[key]

    @torch.no_grad()
    def project(
        self,
        coeffs: torch.Tensor,
        init: torch.Tensor,
        obstacles: torch.Tensor,
        mask: torch.Tensor,
        radii: torch.Tensor,
        end: torch.Tensor | None = None,
        track_history: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """Project B candidates.

        coeffs (B, 2, n+1): the candidates c_bar, ego frame; their dtype (float32 or float64) is used throughout.
        init (B or 1, 3, 2): position, velocity, acceleration at t = 0 (ego frame); (3, 2) is taken as (1, 3, 2).
        obstacles (B or 1, O, 4): x, y, vx, vy at t = 0, predicted at constant velocity (points: v = 0);
            (O, 4) is taken as (1, O, 4). O <= config.max_obstacles.
        mask (B or 1, O) or (O,) bool: True for a real obstacle. Masked slots may hold anything, NaN included.
        radii (B or 1, O) or (O,): circle radius a of each slot, the centre distance to keep (robot radius
            included: `SafetyModel.distance(obstacles, "projection", robot)`).
        end (B or 1, 2): the final position, required when config.free_end is False.
        track_history: also return info["history"] (iterations, B), the residual after each iteration.
        Returns coeffs (B, 2, n+1), residual (B,), info with "obstacle", "velocity", "acceleration" (B,) the three
        terms of the final residual. Not differentiable (runs under no_grad).
        Non-finite coeffs, init, radii, end or active obstacles raise CrowdFMError naming the argument.
        """
        coeffs, init, obstacles, mask, radii, end = self._validate(coeffs, init, obstacles, mask, radii, end)
        return self._iterate(coeffs, init, obstacles, mask, radii, end, track_history)

    def _iterate(self, coeffs, init, obstacles, mask, radii, end, track_history):
        """The alternating minimisation on validated inputs. The alpha/d step (every obstacle slot, the speed and
        acceleration at every time) is one fused loop, `crowdfm.planning.kernels.alpha_d_step`; the rest is a few
        small matmuls per iteration."""
        cfg = self.config
        dtype, device = coeffs.dtype, coeffs.device
        K_all, E_all, H_all, MT, times, bound = self._tensors(dtype, device)
        M = MT.T  # (3N, n) as a transposed view: R @ M runs ~1.5x faster on CPU than with M contiguous
        B, n = coeffs.shape[0], coeffs.shape[2]
        N = times.shape[0]
        rho = cfg.rho
        # Layout: the axis (x, y) leads, (2, B, ...), rows x of every sample then y: the c-update is one matmul
        # over (2B, n) and the obstacle step reads the positions as (2, B, N) planes.

        if mask.shape[0] == 1:  # one obstacle set for the whole batch: keep only its active slots
            keep = mask[0].nonzero().squeeze(1)
            obstacles, radii, mask = obstacles[:, keep], radii[:, keep], mask[:, keep]
        # Masked slots (per-sample sets) zeroed and given radius 0: a zero radius never pushes, so r_o = 0 there
        # (their values, NaN included, never reach the arithmetic).
        obstacles = torch.where(mask[..., None], obstacles, torch.zeros((), dtype=dtype, device=device))
        step_args = (obstacles.contiguous().numpy(), (radii * mask).contiguous().numpy(), times.numpy(), bound.numpy())

        count = mask.sum(dim=1).expand(B)  # (B,) active slots per sample: it selects the linear maps
        if bool((count == count[0]).all()):  # the same maps for the batch: plain matmuls over (2B, k)
            m = int(count[0])
            K, E, H = K_all[m], E_all[m], H_all[m]
            lin = lambda base, X, A: torch.addmm(base, X, A)  # noqa: E731  base + (2B, k) @ (k, n)
        else:  # per-sample maps: batched matmuls over B
            K, E, H = (A.index_select(0, count) for A in (K_all, E_all, H_all))
            lin = lambda base, X, A: base + (X.view(2, B, -1).transpose(0, 1) @ A).transpose(0, 1).reshape(2 * B, -1)  # noqa: E731,E501

        b_eq = init.expand(B, -1, -1)  # (B, 3, 2) rows: position, velocity, acceleration
        if not cfg.free_end:
            b_eq = torch.cat([b_eq, end.expand(B, -1)[:, None, :]], dim=1)  # (B, 4, 2) and the end point
        b_eq = b_eq.permute(2, 0, 1).reshape(2 * B, -1)  # (2B, E)
        c_bar = coeffs.transpose(0, 1).reshape(2 * B, n)  # (2B, n): rows x of every sample, then y

        def residuals(c):
            """alpha/d step at coefficients c (2B, n): R = [sum_j r_o, r_v, r_a] (2B, 3N) and the squared norms of
            r_o, r_v, r_a (3, B)."""
            xva = (c @ MT).view(2, B, 3 * N)  # positions, velocities, accelerations at the sample times
            R, sq = alpha_d_step(xva.numpy(), *step_args)
            return torch.from_numpy(R).view(2 * B, 3 * N), torch.from_numpy(sq)

        def residual_norms(sq):
            """||r_o||_F, ||r_v||_F, ||r_a||_F per sample: 3 x (B,)."""
            return tuple(torch.sqrt(sq))

        # Initialisation from c_bar: alpha, d (the targets), lambda = 0. The c-update's right-hand side is
        # c_bar + lam + rho (targets @ M) with targets = W xva - R (sum_j b_oj = m x - sum_j r_oj for the
        # obstacles, v - r_v, acc - r_a) and rho (W xva) @ M = c_prev G_m, folded into H_m = G_m K_m.
        const = lin(lin(torch.zeros_like(c_bar), c_bar, K), b_eq, E)  # (2B, n): the unchanging part
        R, sq = residuals(c_bar)
        Z = R @ M  # (2B, n)
        lam = torch.zeros_like(c_bar)  # (2B, n) multipliers
        c = c_bar
        history = []
        for it in range(cfg.iterations):
            c = lin(lin(const, torch.add(lam, Z, alpha=-rho), K), c, H)  # (2B, n) the c-update
            R, sq = residuals(c)  # the alpha/d update
            Z = R @ M
            lam = torch.add(lam, Z, alpha=-rho)  # the multiplier update
            if track_history:
                history.append(sum(residual_norms(sq)))
        r_o, r_v, r_a = residual_norms(sq)
        info = {"obstacle": r_o, "velocity": r_v, "acceleration": r_a}
        if track_history:
            info["history"] = torch.stack(history)
        return c.view(2, B, n).transpose(0, 1).contiguous(), r_o + r_v + r_a, info

    def _validate(self, coeffs, init, obstacles, mask, radii, end):
        """Shapes, dtypes and finiteness; returns the inputs as batched tensors of coeffs' dtype."""
        cfg, n = self.config, self.basis.num_coeffs
        if not isinstance(coeffs, torch.Tensor) or coeffs.dtype not in (torch.float32, torch.float64):
            raise CrowdFMError(f"coeffs must be a float32 or float64 torch tensor, got {type(coeffs).__name__} "
                               f"{getattr(coeffs, 'dtype', '')}")
        if coeffs.ndim != 3 or coeffs.shape[1:] != (2, n) or coeffs.shape[0] < 1:
            raise CrowdFMError(f"coeffs must have shape (B, 2, {n}), got {tuple(coeffs.shape)}")
        dtype, device, B = coeffs.dtype, coeffs.device, coeffs.shape[0]
        if device.type != "cpu":
            raise CrowdFMError(f"the projection runs on the CPU (its obstacle step is a numba loop), got coeffs on {device}")
        as_t = lambda x: torch.as_tensor(x, dtype=dtype, device=device)  # noqa: E731
        init, obstacles, radii = as_t(init), as_t(obstacles), as_t(radii)
        mask = torch.as_tensor(mask, device=device)
        if init.ndim == 2:
            init = init[None]
        if obstacles.ndim == 2:
            obstacles = obstacles[None]
        if mask.ndim == 1:
            mask = mask[None]
        if radii.ndim == 1:
            radii = radii[None]
        if init.ndim != 3 or init.shape[1:] != (3, 2) or init.shape[0] not in (1, B):
            raise CrowdFMError(f"init must have shape (B or 1, 3, 2) with B = {B}, got {tuple(init.shape)}")
        if obstacles.ndim != 3 or obstacles.shape[2] != 4 or obstacles.shape[0] not in (1, B):
            raise CrowdFMError(f"obstacles must have shape (B or 1, O, 4) with B = {B}, got {tuple(obstacles.shape)}")
        O = obstacles.shape[1]
        if O > cfg.max_obstacles:
            raise CrowdFMError(f"obstacles has {O} slots, more than ProjectionConfig.max_obstacles = {cfg.max_obstacles}")
        if mask.dtype != torch.bool or mask.ndim != 2 or mask.shape[1] != O or mask.shape[0] not in (1, B):
            raise CrowdFMError(f"mask must be a bool tensor of shape (B or 1, {O}), got {mask.dtype} {tuple(mask.shape)}")
        if radii.ndim != 2 or radii.shape[1] != O or radii.shape[0] not in (1, B):
            raise CrowdFMError(f"radii must have shape ({O},) or (B or 1, {O}), got {tuple(radii.shape)}")
        for name, value in (("coeffs", coeffs), ("init", init), ("radii", radii)):
            if not torch.isfinite(value).all():
                raise CrowdFMError(f"{name} must be finite, got {value[~torch.isfinite(value)][:3].tolist()}")
        if (radii < 0).any():
            raise CrowdFMError(f"radii must be >= 0, got {radii[radii < 0][:3].tolist()}")
        bad = mask & ~torch.isfinite(obstacles).all(dim=-1)
        if bad.any():
            b, o = (int(i) for i in bad.nonzero()[0])
            raise CrowdFMError(f"obstacles[{b}, {o}] is active but not finite: {obstacles[b, o].tolist()}")
        if not cfg.free_end:
            if end is None:
                raise CrowdFMError("end is required when ProjectionConfig.free_end is False")
            end = as_t(end)
            end = end[None] if end.ndim == 1 else end
            if end.ndim != 2 or end.shape[1] != 2 or end.shape[0] not in (1, B):
                raise CrowdFMError(f"end must have shape (B or 1, 2) with B = {B}, got {tuple(end.shape)}")
            if not torch.isfinite(end).all():
                raise CrowdFMError(f"end must be finite, got {end.tolist()[:3]}")
        return coeffs, init, obstacles, mask, radii, end

"""Bernstein-polynomial trajectories (docs/ARCHITECTURE.md "Conventions").

A trajectory is xi = [c_x (n+1), c_y (n+1)]: Bernstein coefficients of order n (default 10) over a horizon
of T seconds (default 5), sampled at N times t_k = T * tau_k with tau_k = linspace(0, 1, N).
As an array: (..., 2, n+1); positions (..., N, 2).

    P     (N, n+1): B_i^n(tau_k)
    Pdot  (N, n+1): dB/dtau / T      (velocity, m/s)
    Pddot (N, n+1): d2B/dtau2 / T^2  (acceleration, m/s^2)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from math import comb

import numpy as np
import torch

from crowdfm.errors import ConfigError


def bernstein_matrix(order: int, tau: np.ndarray) -> np.ndarray:
    """B_i^order(tau) for i = 0..order: (len(tau), order + 1). order < 0 gives zeros (convention)."""
    tau = np.asarray(tau, dtype=np.float64)
    if order < 0:
        return np.zeros((tau.size, 0))
    i = np.arange(order + 1)
    binom = np.array([comb(order, k) for k in i], dtype=np.float64)
    return binom * tau[:, None] ** i * (1.0 - tau[:, None]) ** (order - i)


def _derivative_matrix(order: int, tau: np.ndarray) -> np.ndarray:
    """d/dtau B_i^order = order * (B_{i-1}^{order-1} - B_i^{order-1}): (len(tau), order + 1)."""
    low = bernstein_matrix(order - 1, tau)  # (N, order)
    out = np.zeros((tau.size, order + 1))
    out[:, 1:] += low
    out[:, :-1] -= low
    return order * out


def _second_derivative_matrix(order: int, tau: np.ndarray) -> np.ndarray:
    low = bernstein_matrix(order - 2, tau) if order >= 2 else np.zeros((tau.size, 0))  # (N, order-1)
    out = np.zeros((tau.size, order + 1))
    if order >= 2:
        out[:, 2:] += low
        out[:, 1:-1] -= 2 * low
        out[:, :-2] += low
    return order * (order - 1) * out


@dataclass(frozen=True)
class BernsteinBasis:
    """The basis matrices for one (order, horizon, num_samples) configuration."""

    order: int = 10
    """polynomial order n (n + 1 coefficients per axis)"""
    horizon: float = 5.0
    """trajectory duration T in seconds"""
    num_samples: int = 50
    """number N of evaluation times over [0, T]"""
    smoothness: float = 0.01
    """weight of the acceleration term in the least-squares fit. the plain formula has weight 1, but with
    Pddot in m/s^2 over a 5 s horizon that pulls a fit of a braking or turning robot 0.3-0.5 m off its path;
    0.01 keeps the error under ~0.1 m while still damping noise"""
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self):
        if not (isinstance(self.order, int) and self.order >= 2):
            raise ConfigError(f"order must be an integer >= 2, got {self.order!r}")
        if not (np.isfinite(self.horizon) and self.horizon > 0):
            raise ConfigError(f"horizon must be a positive number of seconds, got {self.horizon!r}")
        if not (isinstance(self.num_samples, int) and self.num_samples >= 2):
            raise ConfigError(f"num_samples must be an integer >= 2, got {self.num_samples!r}")

    @property
    def num_coeffs(self) -> int:
        return self.order + 1

    @cached_property
    def tau(self) -> np.ndarray:
        """(N,) normalised times in [0, 1]."""
        return np.linspace(0.0, 1.0, self.num_samples)

    @cached_property
    def times(self) -> np.ndarray:
        """(N,) times in seconds."""
        return self.tau * self.horizon

    @cached_property
    def P(self) -> np.ndarray:
        return bernstein_matrix(self.order, self.tau)

    @cached_property
    def Pdot(self) -> np.ndarray:
        return _derivative_matrix(self.order, self.tau) / self.horizon

    @cached_property
    def Pddot(self) -> np.ndarray:
        return _second_derivative_matrix(self.order, self.tau) / self.horizon**2

    @cached_property
    def fit_matrix(self) -> np.ndarray:
        """(n+1, N): c = fit_matrix @ x, the regularised least-squares fit (docs/ARCHITECTURE.md "Conventions")."""
        P, A = self.P, self.Pddot
        lhs = P.T @ P + 1e-4 * np.eye(self.num_coeffs) + self.smoothness * A.T @ A
        return np.linalg.solve(lhs, P.T)

    def matrices_at(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """P, Pdot, Pddot at arbitrary normalised times tau: each (len(tau), n+1)."""
        tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
        return (
            bernstein_matrix(self.order, tau),
            _derivative_matrix(self.order, tau) / self.horizon,
            _second_derivative_matrix(self.order, tau) / self.horizon**2,
        )

    # numpy -----------------------------------------------------------------------------------------
    def positions(self, coeffs: np.ndarray) -> np.ndarray:
        """coeffs (..., 2, n+1) -> positions (..., N, 2)."""
        return np.einsum("kn,...dn->...kd", self.P, coeffs)

    def velocities(self, coeffs: np.ndarray) -> np.ndarray:
        """coeffs (..., 2, n+1) -> velocities (..., N, 2)."""
        return np.einsum("kn,...dn->...kd", self.Pdot, coeffs)

    def accelerations(self, coeffs: np.ndarray) -> np.ndarray:
        """coeffs (..., 2, n+1) -> accelerations (..., N, 2)."""
        return np.einsum("kn,...dn->...kd", self.Pddot, coeffs)

    def fit(self, path: np.ndarray) -> np.ndarray:
        """path (..., N, 2) sampled at `times` -> coeffs (..., 2, n+1)."""
        path = np.asarray(path, dtype=np.float64)
        if path.shape[-2:] != (self.num_samples, 2):
            raise ConfigError(f"path must have shape (..., {self.num_samples}, 2), got {path.shape}")
        return np.einsum("nk,...kd->...dn", self.fit_matrix, path)

    # torch -----------------------------------------------------------------------------------------
    def torch_matrices(self, dtype=torch.float32, device="cpu") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """P, Pdot, Pddot as torch tensors (cached per dtype/device)."""
        key = (dtype, str(device))
        if key not in self._cache:
            self._cache[key] = tuple(torch.as_tensor(m, dtype=dtype, device=device) for m in (self.P, self.Pdot, self.Pddot))
        return self._cache[key]

    def positions_torch(self, coeffs: torch.Tensor) -> torch.Tensor:
        """coeffs (..., 2, n+1) -> positions (..., N, 2), differentiable."""
        P = self.torch_matrices(coeffs.dtype, coeffs.device)[0]
        return (coeffs @ P.T).transpose(-1, -2).contiguous()  # contiguous: downstream costs run ~3x faster

    def straight_line(self, start: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Coefficients of the constant-velocity path from `start` (2,) with `velocity` (2,): (2, n+1)."""
        # Bernstein coefficients of a linear function are its values at i/n.
        s = np.linspace(0.0, 1.0, self.num_coeffs)
        return np.asarray(start, float)[:, None] + np.asarray(velocity, float)[:, None] * self.horizon * s[None, :]


DEFAULT_BASIS = BernsteinBasis()


# ---------------------------------------------------------------------------------------------- comparing paths
def mean_waypoint_distance(a, b):
    """Mean over the N times of ||a(t) - b(t)||_2: positions a (..., N, 2) and b (..., N, 2), broadcast against
    each other, -> (...). The HLP of a path against what a person did, a scorer label's distance, the distance
    between two modes. torch in, torch out (differentiable); numpy in, numpy out."""
    if isinstance(a, torch.Tensor):
        return torch.linalg.vector_norm(a - b, dim=-1).mean(dim=-1)
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1).mean(axis=-1)


def greedy_modes(positions, radius: float, max_modes: int | None = None) -> list[int]:
    """Distinct modes among trajectories, greedily in their order: trajectory i opens a mode when its
    `mean_waypoint_distance` to every one that opened a mode before it is >= `radius`; stop once `max_modes`
    are open. positions (K, N, 2) torch or numpy -> the indices that opened a mode, ascending."""
    opened: list[int] = []
    for i in range(len(positions)):
        if max_modes is not None and len(opened) >= max_modes:
            break
        if not opened or bool((mean_waypoint_distance(positions[i], positions[opened]) >= radius).all()):
            opened.append(i)
    return opened

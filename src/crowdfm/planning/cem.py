"""Planner "cem": PRIEST's sampling optimiser, a cross-entropy method around the projection (docs/ARCHITECTURE.md).

One cycle:
1. Obstacles from the observation (non-finite points/tracks masked; a non-finite robot state raises): the
   projection gets the nearest `projection.num_static` points and `projection.num_dynamic` pedestrians, the
   costs get every point and pedestrian.
2. Reference: the straight line from the robot along `heading` (towards the subgoal), as long as the robot
   covers in the horizon at `desired_speed` but no longer than the distance to the goal.
3. Samples: the smoothest trajectories (least ||acc||^2) from the current state through a mid via-point offset
   normal to the reference by N(0, via_std) and an end via-point at a random fraction U(min_progress, 1) of the
   reference, offset by N(0, end_std); plus smooth Gaussian perturbations of the coefficients; of `oversample`
   times as many drawn, those of lowest J before projection are kept (PRIEST's filter). With a warm start,
   `warm_fraction` of the samples are the previous plan (shifted, see `_shift`) plus perturbations.
4. `iterations` times: project every sample (init = (0, 0), obs.velocity, obs.acceleration), score it by the
   cost function J (`crowdfm.planning.selection`: residual, smoothness, path deviation from the reference line,
   distance of the end to the reference end, collision hinge),
   keep the `num_elites` lowest J (PRIEST keeps the lowest residuals and then scores them; but J contains the
   residual, the residual is exactly 0 for every sample that meets all constraints, and with a free end point
   the samples that stop short of an obstacle are the feasible ones, so ranking by residual picks stoppers),
   refit a Gaussian over the 22 coefficients with weights exp(-(J - min J) / temperature), smooth it
   (mu <- (1 - mean_rate) mu + mean_rate mu_new, the same for the covariance), and replace the non-elites by
   the best (by J before projection) of `oversample` times as many samples from it.
5. The final elites are the candidates: collision-free ones first (the safety model's "free" distance kept over
   the whole horizon from every obstacle), each group by J; the safety model's tiers choose
   (`CostFunction.select`). `Plan.safe` is the one definition (`plan_safety`: contact-free over the first second).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from crowdfm.errors import ConfigError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.projection import Projection, ProjectionConfig, initial_state
from crowdfm.planning.selection import CostConfig, CostFunction, SafetyModel, Scene, free_first, plan_safety
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis, greedy_modes


@dataclass(frozen=True)
class CEMConfig:
    """Sampling, scoring and refitting of the CEM; the projection's own numbers are in `projection`."""

    num_samples: int = 120
    """trajectories projected per iteration (PRIEST: 200-ish)"""
    num_elites: int = 40
    """lowest-residual samples kept and scored per iteration (PRIEST: 80)"""
    iterations: int = 4
    """CEM iterations (PRIEST: 12)"""
    oversample: int = 4
    """draw this many times the samples needed and keep the lowest J before projecting (PRIEST: 30)"""
    temperature: float = 0.9
    """weights of the refit are exp(-(J - min J) / temperature)"""
    mean_rate: float = 0.7
    """smoothing of the refit: mu <- (1 - mean_rate) mu + mean_rate mu_new (the same for the covariance)"""
    min_std: float = 0.02
    """floor on the refit's standard deviation per coefficient, m (keeps the Gaussian from collapsing)"""
    via_std: float = 0.8
    """std of the mid via-point's offset normal to the reference, m"""
    end_std: float = 0.5
    """std of the end via-point's offset normal to the reference, m"""
    min_progress: float = 0.3
    """the end via-point lies at a fraction U(min_progress, 1) of the reference (varied speeds)"""
    perturbation_std: float = 0.1
    """scale of the smooth (random-walk over control points) Gaussian perturbation of samples, m"""
    warm_start: bool = True
    """seed part of the samples with the previous cycle's plan"""
    warm_fraction: float = 0.5
    """fraction of the first iteration's samples drawn around the warm start"""
    control_dt: float = 0.1
    """time between cycles, s: the previous plan is shifted by it"""
    seed: int = 0
    """seed of the planner's torch.Generator (reset() reseeds it)"""
    cost: CostConfig = field(default_factory=CostConfig)
    """the cost function J's weights and reference line"""
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    """the projection's configuration"""
    safety: SafetyModel = field(default_factory=SafetyModel)
    """how far to keep from people and points (projection circles, collision hinge, collision-free test)"""
    robot: RobotSpec = field(default_factory=RobotSpec)
    """the robot (radius, speed and acceleration bounds)"""

    def __post_init__(self):
        for name in ("num_samples", "num_elites", "iterations", "oversample"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"CEMConfig.{name} must be an integer >= 1, got {v!r}")
        if self.num_samples < 2:
            raise ConfigError(f"CEMConfig.num_samples must be >= 2 (a Gaussian is fitted), got {self.num_samples}")
        if self.num_elites > self.num_samples:
            raise ConfigError(f"CEMConfig.num_elites ({self.num_elites}) must be <= num_samples ({self.num_samples})")
        for name in ("temperature", "control_dt"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"CEMConfig.{name} must be a positive finite number, got {v!r}")
        for name in ("min_std", "via_std", "end_std", "perturbation_std"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"CEMConfig.{name} must be a finite number >= 0, got {v!r}")
        for name in ("mean_rate", "min_progress", "warm_fraction"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0 <= v <= 1):
                raise ConfigError(f"CEMConfig.{name} must be in [0, 1], got {v!r}")
        if not isinstance(self.seed, int):
            raise ConfigError(f"CEMConfig.seed must be an integer, got {self.seed!r}")
        for name, cls in (("cost", CostConfig), ("projection", ProjectionConfig), ("safety", SafetyModel),
                          ("robot", RobotSpec)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"CEMConfig.{name} must be a {cls.__name__}, got {getattr(self, name)!r}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "CEMConfig":
        """"default" (closed loop on a CPU), "fast" (about half the time) or "priest" (PRIEST's own sizes)."""
        presets = {
            "default": {},
            "fast": {"num_samples": 64, "num_elites": 24, "iterations": 3},
            "priest": {"num_samples": 200, "num_elites": 80, "iterations": 12},
        }
        if name not in presets:
            raise ConfigError(f"unknown CEM preset {name!r}; known presets: {', '.join(presets)}")
        return cls(**{**presets[name], **overrides})


@dataclass
class _Outcome:
    """What one optimisation leaves: the final elites (sorted, collision-free first) and every iteration's."""

    coeffs: torch.Tensor  # (E, 2, n+1)
    costs: torch.Tensor  # (E,) J
    residuals: torch.Tensor  # (E,)
    free: torch.Tensor  # (E,) bool collision-free
    clearance: torch.Tensor  # (E,) m
    pool: list  # per iteration (coeffs (E, 2, n+1), J (E,), residuals (E,))
    scene: Scene  # every obstacle and the reference line, for the costs
    timings: dict


@register_planner("cem")
class CEMPlanner:
    """`make_planner("cem", config=CEMConfig(...))` or `config="fast"`; `plan(obs) -> Plan`."""

    name = "cem"

    def __init__(self, config: CEMConfig | str = "default", basis: BernsteinBasis = DEFAULT_BASIS):
        self.config = CEMConfig.preset(config) if isinstance(config, str) else config
        if not isinstance(self.config, CEMConfig):
            raise ConfigError(f"config must be a CEMConfig or a preset name, got {type(config).__name__}")
        self.basis = basis
        self.projection = Projection(self.config.projection, basis, self.config.robot)
        self.cost = CostFunction(self.config.cost, self.config.safety, self.config.robot, basis)
        self._via = torch.as_tensor(self._via_matrix(), dtype=torch.float32)  # (n+1, 5)
        n = basis.num_coeffs
        self._walk = torch.tril(torch.ones(n, n))  # (n+1, n+1) cumulative sum over control points
        self._walk[:, 0] = 0.0  # the first control point (the start) is never perturbed
        self._walk /= np.sqrt(n - 1)
        tau = np.clip((basis.times + self.config.control_dt) / basis.horizon, 0.0, 1.0)
        self._shift_P = basis.matrices_at(tau)[0]  # (N, n+1) positions at t + dt
        self._shift_Pdot = basis.matrices_at(tau[:1])[1]  # (1, n+1) velocity at dt
        self.generator = torch.Generator()
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and reseed the generator (episodes are reproducible)."""
        self._previous: np.ndarray | None = None  # (2, n+1) last plan, in its own ego frame
        self.generator.manual_seed(self.config.seed)

    # ------------------------------------------------------------------------------------------- planning
    def plan(self, observation: Observation) -> Plan:
        """One cycle: see the module docstring."""
        warm = self._shift(self._previous) if (self.config.warm_start and self._previous is not None) else None
        out = self._optimise(observation, warm)
        choice = self.cost.select(out.coeffs, out.costs, out.scene)  # the elites are sorted free first, by J
        coeffs, best = choice.candidates.numpy(), choice.index
        safe, clearance_now = plan_safety(coeffs[best], observation, self.config.safety, self.config.robot, self.basis,
                                          out.scene.obstacles)
        self._previous = coeffs[best].astype(np.float64)
        costs = np.concatenate([out.costs.numpy(), np.full(len(coeffs) - len(out.costs), np.inf, np.float32)])
        return Plan(
            coeffs=coeffs[best],
            waypoints=self.basis.positions(coeffs[best]).astype(np.float32),
            safe=safe,
            evasive=choice.tier == "evade",
            candidates=coeffs,
            costs=costs,
            chosen=best,
            timings=out.timings,
            info={"residual": float(out.residuals[best]) if best < len(out.residuals) else 0.0,
                  "clearance": float(choice.clearance[best]), "clearance_safe_horizon": clearance_now,
                  "num_collision_free": int(out.free.sum()), "tier": choice.tier,
                  "option": choice.option(len(out.coeffs)), "warm_start": warm is not None},
        )

    def expert_modes(self, observation: Observation, max_modes: int = 8, min_distance: float = 0.5):
        """The up to `max_modes` lowest-cost distinct collision-free trajectories of one optimisation (no warm
        start; the planner's warm start is neither used nor changed). Candidates are the elites of every
        iteration; a candidate is kept when its mean waypoint distance to each one kept before is at least
        `min_distance` (m). Returns coeffs (M, 2, n+1) float32, costs J (M,), residuals (M,), M <= max_modes,
        lowest cost first."""
        if not (isinstance(max_modes, int) and max_modes >= 1):
            raise ConfigError(f"max_modes must be an integer >= 1, got {max_modes!r}")
        if not (np.isfinite(min_distance) and min_distance >= 0):
            raise ConfigError(f"min_distance must be a finite number >= 0, got {min_distance!r}")
        out = self._optimise(observation, None)
        coeffs = torch.cat([c for c, _, _ in out.pool])  # (iterations * E, 2, n+1)
        J = torch.cat([j for _, j, _ in out.pool])
        residuals = torch.cat([r for _, _, r in out.pool])
        free = self.cost.collision_free(coeffs, out.scene)[0]
        idx = torch.nonzero(free).flatten()
        idx = idx[torch.argsort(J[idx], stable=True)]
        chosen = idx[greedy_modes(self.basis.positions_torch(coeffs[idx]), min_distance, max_modes)]
        return coeffs[chosen].numpy(), J[chosen].numpy(), residuals[chosen].numpy()

    # ----------------------------------------------------------------------------------------- internals
    def _optimise(self, observation: Observation, warm: np.ndarray | None) -> _Outcome:
        cfg, pcfg = self.config, self.config.projection
        t_start = time.perf_counter()
        timings = {"obstacles": 0.0, "sampling": 0.0, "projection": 0.0, "scoring": 0.0}
        obs = observation.sanitized()
        scene = self.cost.scene(obs)  # every obstacle: the costs
        proj_obs = scene.obstacles.nearest(pcfg.num_static, pcfg.num_dynamic)  # the projection's nearest
        proj_radii = cfg.safety.distance(proj_obs, "projection", cfg.robot)  # (O,)
        filter_scene = self.cost.scene(obs, proj_obs)  # the projection's obstacles: PRIEST's filter before it
        init = initial_state(obs)
        t = time.perf_counter()
        timings["obstacles"] += (t - t_start) * 1e3

        samples = self._initial_samples(init[0], scene.reference, warm, filter_scene)  # (B, 2, n+1)
        flat = samples.flatten(1).double()
        mean, cov = flat.mean(dim=0), torch.cov(flat.T)
        timings["sampling"] += (time.perf_counter() - t) * 1e3
        pool = []
        for it in range(cfg.iterations):
            t = time.perf_counter()
            projected, residual, _ = self.projection.project(samples, init, proj_obs.states, proj_obs.mask, proj_radii)
            t2 = time.perf_counter()
            timings["projection"] += (t2 - t) * 1e3
            J_all = self.cost.score(projected, residual, scene)  # (B,)
            elite = torch.argsort(J_all, stable=True)[: cfg.num_elites]
            elites, res, J = projected[elite], residual[elite], J_all[elite]
            pool.append((elites, J, res))
            t3 = time.perf_counter()
            timings["scoring"] += (t3 - t2) * 1e3
            if it == cfg.iterations - 1:
                break
            mean, cov = self._refit(elites, J, mean, cov)
            fresh = self._best_unprojected(self._draw(mean, cov, cfg.oversample * (cfg.num_samples - cfg.num_elites)),
                                           cfg.num_samples - cfg.num_elites, filter_scene)
            samples = torch.cat([elites, fresh])
            timings["sampling"] += (time.perf_counter() - t3) * 1e3

        t = time.perf_counter()
        free, clearance = self.cost.collision_free(elites, scene)
        order = free_first(J, free)
        timings["scoring"] += (time.perf_counter() - t) * 1e3
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        return _Outcome(elites[order], J[order], res[order], free[order], clearance[order], pool, scene, timings)

    def _via_matrix(self) -> np.ndarray:
        """(n+1, 5): coefficients of the least-||acc||^2 trajectory through [p0, v0, a0, p(T/2), p(T)]."""
        b = self.basis
        P_mid = b.matrices_at(np.array([0.5]))[0][0]
        A = np.stack([b.P[0], b.Pdot[0], b.Pddot[0], P_mid, b.P[-1]])  # (5, n+1)
        n = b.num_coeffs
        kkt = np.block([[b.Pddot.T @ b.Pddot + 1e-6 * np.eye(n), A.T], [A, np.zeros((5, 5))]])
        return np.linalg.inv(kkt)[:n, n:]

    def _perturb(self, k: int) -> torch.Tensor:
        """k smooth perturbations (k, 2, n+1): a random walk over the control points, zero at the start."""
        z = torch.randn(k, 2, self.basis.num_coeffs, generator=self.generator)
        return self.config.perturbation_std * z @ self._walk.T

    def _best_unprojected(self, samples: torch.Tensor, k: int, scene: Scene) -> torch.Tensor:
        """The k of `samples` (K, 2, n+1) with the lowest J before projection (residual taken as 0) against the
        projection's obstacles: PRIEST's filter by collision cost, with the progress terms added because our end
        point is free (by collision alone, samples that stop short would win)."""
        J = self.cost.score(samples, torch.zeros(len(samples)), scene)
        return samples[torch.argsort(J, stable=True)[:k]]

    def _initial_samples(self, init, reference, warm: np.ndarray | None, scene: Scene) -> torch.Tensor:
        """First iteration's samples (B, 2, n+1): the best of oversample x as many via-point samples,
        and samples around the warm start if given."""
        ref_end = reference[-1]
        cfg, B, g = self.config, self.config.num_samples, self.generator
        num_warm = 0 if warm is None else max(1, int(round(cfg.warm_fraction * B)))
        k = cfg.oversample * (B - num_warm)
        normal = torch.stack([-ref_end[1], ref_end[0]]) / ref_end.norm().clamp(min=1e-6)  # (2,)
        progress = cfg.min_progress + (1 - cfg.min_progress) * torch.rand(k, 1, generator=g)  # (k, 1)
        mid = 0.5 * progress * ref_end + cfg.via_std * torch.randn(k, 1, generator=g) * normal  # (k, 2)
        end = progress * ref_end + cfg.end_std * torch.randn(k, 1, generator=g) * normal
        rhs = torch.stack([init[0].expand(k, 2), init[1].expand(k, 2), init[2].expand(k, 2), mid, end], dim=1)
        samples = (self._via @ rhs).transpose(1, 2) + self._perturb(k)  # (k, 2, n+1)
        samples = self._best_unprojected(samples, B - num_warm, scene)
        if num_warm:
            warm_t = torch.as_tensor(warm, dtype=torch.float32)[None]
            around = warm_t + self._perturb(num_warm)
            around[0] = warm_t[0]  # the shifted plan itself
            samples = torch.cat([around, samples])
        return samples

    def _refit(self, elites, J, mean, cov) -> tuple[torch.Tensor, torch.Tensor]:
        """Weighted Gaussian over the elites' coefficients, smoothed with the previous one (float64)."""
        rate = self.config.mean_rate
        w = torch.exp(-(J - J.min()).double() / self.config.temperature)
        w = w / w.sum()  # (E,)
        flat = elites.flatten(1).double()  # (E, 2(n+1))
        mean_new = w @ flat
        diff = flat - mean_new
        cov_new = (w[:, None] * diff).T @ diff
        return (1 - rate) * mean + rate * mean_new, (1 - rate) * cov + rate * cov_new

    def _draw(self, mean: torch.Tensor, cov: torch.Tensor, k: int) -> torch.Tensor:
        """k samples (k, 2, n+1) of N(mean, cov + min_std^2 I)."""
        evals, evecs = torch.linalg.eigh(cov)
        root = evecs * torch.sqrt(evals.clamp(min=0.0) + self.config.min_std**2)  # (D, D): root @ root.T = cov'
        z = torch.randn(k, mean.shape[0], generator=self.generator, dtype=torch.float64)
        return (mean + z @ root.T).float().reshape(k, 2, self.basis.num_coeffs)

    def _shift(self, previous: np.ndarray) -> np.ndarray:
        """The previous plan (2, n+1) in the new ego frame, assuming the robot followed it for control_dt:
        sampled at t + dt (held at its end beyond the horizon), moved to start at the origin, rotated so that
        its direction of travel at dt is +x (a unicycle heads where it moves), and refitted."""
        path = self._shift_P @ previous.T  # (N, 2) old frame
        vel = (self._shift_Pdot @ previous.T)[0]  # (2,)
        theta = float(np.arctan2(vel[1], vel[0])) if np.linalg.norm(vel) > 0.05 else 0.0
        c, s = np.cos(theta), np.sin(theta)
        rotated = (path - path[0]) @ np.array([[c, -s], [s, c]])  # rows: R(-theta) (p - p0)
        return self.basis.fit(rotated)

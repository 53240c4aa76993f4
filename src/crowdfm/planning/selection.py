"""Choosing among candidate trajectories: the safety model, the cost function J and the "collision-free first"
rule, shared by `cem`, the Crowd-FM planners, the expert that makes the training data, the HLP benchmark and the
scorer's training.

    safety = SafetyModel()                        # how far to stay from people and points, per use
    cost = CostFunction(CostConfig(), safety, RobotSpec())
    scene = cost.scene(observation)               # once per cycle: obstacles over the horizon, reference line
    J = cost.score(coeffs, residual, scene)       # (K,) lower is better
    free, clearance = cost.collision_free(coeffs, scene)
    order = free_first(J, free)                   # collision-free candidates first, each group by J

The safety model. Contact is the world's rule: a pedestrian is touched when the centres come closer than the
robot radius plus `ped_radius` (0.3 + 0.2 = 0.5 m, `WorldConfig.ped_collision_distance`), a wall when it comes
closer than the robot radius (a LiDAR point has `point_radius` 0). Each use adds its own margin to contact, for
pedestrians and for points (`Clearance`):

    use         pedestrian      point     what reads it
    projection  0.5 + 0.15      0.3 + 0.1 the PRIEST projection's circles and the collision hinge of J
    free        0.5 + 0.05      0.3 + 0   "collision-free" over the whole horizon (selection, `Plan.safe` of cem/crowdfm)
    guidance    0.5 + 0.1       0.3 + 0.3 the flow guidance's hinge (`crowdfm.planning.guidance`)

(These reproduce the numbers the planners used before there was one safety model; issue 14 revisits them.)

Cost terms (batched torch over candidate positions (B, N, 2) at the basis times; obstacles by their predicted
positions `obstacles_xy` (B or 1, O, N, 2), a mask (B or 1, O) and the required centre distance per slot
`distance` (O,) or (B or 1, O)); lower is better; all differentiable in `positions`:
    J = residual + w_smoothness (||xddot|| + ||yddot||) + w_track path deviation from the reference line
        + w_goal ||end - reference end|| + w_collision ||max(0, 1 - dist^2 / a^2)||      (PRIEST's J)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from crowdfm.errors import ConfigError
from crowdfm.observation import Observation
from crowdfm.planning.obstacles import ObstacleSet, build_obstacles, predict
from crowdfm.robot import RobotSpec
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

USES = ("projection", "free", "guidance", "contact")
"""what the safety model's distances are for; "contact" is the world's contact distance itself (no margin)"""
ESCAPE_HEADINGS = (-90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0)
"""degrees from the robot's heading that the escape manoeuvres steer to (`CostFunction.escapes`)"""
ESCAPE_SPEEDS = (1.0, 0.5)
"""their speeds, times RobotSpec.v_max"""
ESCAPE_DT = 0.1
"""s, their control step (the velocity baselines' 10 Hz)"""


def _check_nonnegative(owner: str, **values) -> None:
    for name, v in values.items():
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
            raise ConfigError(f"{owner}.{name} must be a finite number >= 0, got {v!r}")


# ---------------------------------------------------------------------------------------------- safety model
@dataclass(frozen=True)
class Clearance:
    """Extra centre distance beyond contact, m, that one use of the safety model asks for."""

    ped: float
    """beyond contact with a pedestrian"""
    point: float
    """beyond contact with a LiDAR point (a wall)"""

    def __post_init__(self):
        _check_nonnegative("Clearance", ped=self.ped, point=self.point)


@dataclass(frozen=True)
class SafetyModel:
    """How far a trajectory keeps from pedestrians and points, for each use (see the module docstring)."""

    ped_radius: float = 0.2
    """a pedestrian's body radius, m: with the robot radius the world's contact distance (0.5 m)"""
    point_radius: float = 0.0
    """a LiDAR point's radius, m: contact at the robot radius, the world's wall rule"""
    projection: Clearance = field(default_factory=lambda: Clearance(ped=0.15, point=0.1))
    """margins of the projection's circles and of the collision hinge in J"""
    free: Clearance = field(default_factory=lambda: Clearance(ped=0.05, point=0.0))
    """margins of the collision-free test"""
    guidance: Clearance = field(default_factory=lambda: Clearance(ped=0.1, point=0.3))
    """margins of the flow guidance's hinge"""
    ped_growth: float = 0.0
    """m per second of look-ahead added to the "free" margin around pedestrians (collision-free test, margin tier,
    evasion score): the constant-velocity prediction's error grows with look-ahead (`bench/prediction_error.py`:
    its median grows at ~0.15 m/s on ETH/UCY and 0.18-0.27 m/s in the PEDSIM worlds, its p90 at 0.43 and
    0.48-0.75 m/s); 0: the same margin at every time"""
    prefer: float = 0.0
    """selection: among the collision-free candidates, those keeping this much more than the "free" distance come
    first (the "margin" tier), m; 0: no such tier"""
    evade: bool = False
    """selection when no candidate is collision-free: True picks the candidate, or a straight stop, with the
    largest evasion score (`CostFunction.evasion`); False picks the best-ranked one"""
    escapes: bool = False
    """with `evade`: the evasion also weighs escape manoeuvres (`CostFunction.escapes`: turn towards a heading
    30-90 degrees off either side, or keep straight, at full or half speed, within the dynamic limits), not only
    the candidates and the straight stop"""
    evade_horizon: float = 2.0
    """seconds of look-ahead of the evasion score"""
    evade_slack: float = 0.25
    """m/s: the evasion score forgives a conflict this much per second it lies ahead (later ones can still be avoided)"""
    evade_slack_points: bool = True
    """whether that slack also forgives conflicts with LiDAR points (walls); False: only those with pedestrians,
    whose predicted positions grow uncertain with look-ahead, and a wall ahead counts in full"""
    ghost_radius: float = 0.0
    """LiDAR points closer than this to a tracked pedestrian's centre are returns from that person, not static
    obstacles, and are left out of the obstacle sets (the person is there as a track), m; 0: keep every point"""
    safe_horizon: float = 1.0
    """`Plan.safe`: the chosen trajectory keeps contact distance from every point and predicted pedestrian over
    this many seconds (`plan_safety`)"""

    def __post_init__(self):
        _check_nonnegative("SafetyModel", ped_radius=self.ped_radius, point_radius=self.point_radius,
                           ped_growth=self.ped_growth, prefer=self.prefer, evade_slack=self.evade_slack,
                           ghost_radius=self.ghost_radius)
        for name in ("evade_horizon", "safe_horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"SafetyModel.{name} must be a positive number of seconds, got {v!r}")
        for name in ("evade", "escapes", "evade_slack_points"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"SafetyModel.{name} must be True or False, got {getattr(self, name)!r}")
        for use in USES[:3]:
            if not isinstance(getattr(self, use), Clearance):
                raise ConfigError(f"SafetyModel.{use} must be a Clearance, got {getattr(self, use)!r}")

    def obstacles(self, obs: Observation, num_static: int | None = None, num_dynamic: int | None = None) -> ObstacleSet:
        """The obstacle set of a sanitized observation as this model sees it: ghost points left out."""
        return build_obstacles(obs, num_static, num_dynamic, ghost_radius=self.ghost_radius)

    def body(self, obstacles: ObstacleSet, use: str) -> torch.Tensor:
        """Per slot the obstacle's radius as `use` sees it, body + margin, without the robot (..., O)."""
        if use not in USES:
            raise ConfigError(f"safety use must be one of {USES}, got {use!r}")
        margin = Clearance(ped=0.0, point=0.0) if use == "contact" else getattr(self, use)
        point, ped = self.point_radius + margin.point, self.ped_radius + margin.ped
        slots = obstacles.mask.shape[-1]
        per_slot = torch.full(obstacles.mask.shape, ped, dtype=obstacles.states.dtype, device=obstacles.states.device)
        per_slot[..., : min(obstacles.num_static, slots)] = point
        return per_slot

    def distance(self, obstacles: ObstacleSet, use: str, robot: RobotSpec) -> torch.Tensor:
        """Per slot the centre distance `use` asks for, robot radius + body + margin (..., O)."""
        return robot.radius + self.body(obstacles, use)

    def free_distance(self, obstacles: ObstacleSet, robot: RobotSpec, times: torch.Tensor) -> torch.Tensor:
        """(O, N) the collision-free test's centre distance per slot at each of `times` (N,) s: the "free" distance,
        plus `ped_growth` per second of look-ahead for pedestrian slots."""
        base = self.distance(obstacles, "free", robot)  # (O,)
        is_ped = torch.zeros_like(base)
        is_ped[obstacles.num_static:] = 1.0
        return base[:, None] + self.ped_growth * is_ped[:, None] * times.to(base.dtype)[None]


# ---------------------------------------------------------------------------------------------- cost terms
def sq_dist(positions: torch.Tensor, obstacles_xy: torch.Tensor) -> torch.Tensor:
    """Squared distance of every waypoint (B, N, 2) to every obstacle (B|1, O, N, 2) at the same time: (B, O, N)."""
    # x and y first and contiguous: torch on CPU is slow at elementwise work over a trailing axis of size 2.
    p = positions.permute(2, 0, 1).contiguous()[:, :, None, :]  # (2, B, 1, N)
    d = p - obstacles_xy.permute(3, 0, 1, 2).contiguous()  # (2, B, O, N)
    return torch.square(d[0]).addcmul_(d[1], d[1])


def _slots(distance: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A required distance per slot (O,) or (B|1, O), shaped to broadcast against (B, O, N): (B|1, O, 1)."""
    distance = torch.as_tensor(distance, dtype=like.dtype, device=like.device)
    return (distance[None] if distance.ndim == 1 else distance)[..., None]


def collision_cost(positions, obstacles_xy, mask, distance) -> torch.Tensor:
    """PRIEST's obstacle cost: || max(0, f) ||_2 over every (obstacle, time), f = 1 - dist^2 / a^2 with a the
    required centre distance of the slot (f > 0 inside the circle). Returns (B,)."""
    a = _slots(distance, positions)
    f = (1 - sq_dist(positions, obstacles_xy) / (a * a)).clamp(min=0.0) * mask[..., None]  # (B, O, N)
    return torch.sqrt((f * f).sum(dim=(1, 2)))


def min_clearance(positions, obstacles_xy, mask, distance) -> torch.Tensor:
    """Smallest centre distance minus the required one over every active slot and time: min over (m, k) of
    ||p_k - o_m(t_k)|| - distance_m; +inf without obstacles. Returns (B,)."""
    if obstacles_xy.shape[-3] == 0:
        return positions.new_full((positions.shape[0],), float("inf"))
    gap = torch.sqrt(sq_dist(positions, obstacles_xy)) - _slots(distance, positions)  # (B, O, N)
    return gap.masked_fill(~mask[..., None], float("inf")).flatten(1).amin(dim=1)


def goal_cost(positions, target) -> torch.Tensor:
    """Distance of the end point to `target` (2,) or (B, 2): (B,)."""
    target = torch.as_tensor(target, dtype=positions.dtype, device=positions.device)
    return torch.linalg.vector_norm(positions[:, -1] - target, dim=-1)


def path_deviation(positions, path) -> torch.Tensor:
    """Mean over waypoints of the distance to the polyline `path` (R, 2) (R >= 1; R = 1 is a point): (B,)."""
    path = torch.as_tensor(path, dtype=positions.dtype, device=positions.device)
    if path.shape[0] == 1:
        return torch.linalg.vector_norm(positions - path[0], dim=-1).mean(dim=1)
    start, seg = path[:-1], path[1:] - path[:-1]  # (S, 2) each
    rel = positions[:, :, None, :] - start  # (B, N, S, 2)
    length2 = (seg * seg).sum(dim=-1).clamp(min=1e-12)  # (S,)
    u = ((rel * seg).sum(dim=-1) / length2).clamp(0.0, 1.0)  # (B, N, S) position along each segment
    gap = rel - u[..., None] * seg  # (B, N, S, 2)
    return torch.sqrt((gap * gap).sum(dim=-1)).amin(dim=2).mean(dim=1)


def smoothness_cost(accelerations) -> torch.Tensor:
    """PRIEST's smoothness: ||xddot||_2 + ||yddot||_2 over the N times, accelerations (B, N, 2): (B,)."""
    return torch.linalg.vector_norm(accelerations, dim=1).sum(dim=-1)


# ---------------------------------------------------------------------------------------------- the rule
def free_first(rank, free):
    """The candidates' order (..., K): collision-free ones first, each group by ascending `rank` (stable, so
    equal ranks keep their index order). rank (..., K) float, free (..., K) bool; torch or numpy in, the same out."""
    if isinstance(rank, np.ndarray):
        return free_first(torch.as_tensor(rank), torch.as_tensor(free)).numpy()
    order = torch.argsort(rank, dim=-1, stable=True)
    blocked = (~torch.gather(free, -1, order)).to(torch.int8)
    return torch.gather(order, -1, torch.argsort(blocked, dim=-1, stable=True))


def choosable(free):
    """The same rule as a mask (..., K): what `free_first` chooses among, the collision-free candidates, or all of
    them when none is (its first is the lowest rank where this is True). free (..., K) bool; torch or numpy in,
    the same out."""
    if isinstance(free, np.ndarray):
        return free | ~free.any(axis=-1, keepdims=True)
    return free | ~free.any(dim=-1, keepdim=True)


# ---------------------------------------------------------------------------------------------- cost function
@dataclass(frozen=True)
class CostConfig:
    """The weights of J and its reference line."""

    desired_speed: float = 1.0
    """speed that sets the reference length, m/s"""
    w_smoothness: float = 0.1
    """weight of ||xddot|| + ||yddot|| in J"""
    w_track: float = 0.3
    """weight of the mean distance to the reference line in J"""
    w_goal: float = 2.0
    """weight of the end point's distance to the reference end in J"""
    w_collision: float = 5.0
    """weight of the collision hinge ||max(0, 1 - dist^2/a^2)|| in J"""

    def __post_init__(self):
        if isinstance(self.desired_speed, bool) or not (np.isfinite(self.desired_speed) and self.desired_speed > 0):
            raise ConfigError(f"CostConfig.desired_speed must be a positive finite number, got {self.desired_speed!r}")
        _check_nonnegative("CostConfig", w_smoothness=self.w_smoothness, w_track=self.w_track, w_goal=self.w_goal,
                           w_collision=self.w_collision)


@dataclass(frozen=True)
class Scene:
    """What the cost function needs of one observation, built once per cycle by `CostFunction.scene`."""

    obstacles: ObstacleSet
    """the obstacle slots (O,) the costs look at"""
    positions: torch.Tensor
    """(1, O, N, 2) their positions at the basis times (points still, pedestrians at constant velocity)"""
    reference: torch.Tensor
    """(2, 2) the reference line: from the robot to the reference end"""
    hinge_distance: torch.Tensor
    """(O,) the collision hinge's circle radius per slot (safety use "projection")"""
    free_distance: torch.Tensor
    """(O, N) the collision-free test's centre distance per slot and basis time (safety use "free", growing with
    look-ahead by `SafetyModel.ped_growth` around pedestrians)"""
    velocity: float
    """the robot's forward speed, m/s (the stop option of evasion brakes from it)"""


class CostFunction:
    """J, the collision-free test and the reference line of one configuration (see the module docstring)."""

    def __init__(self, config: CostConfig = CostConfig(), safety: SafetyModel = SafetyModel(),
                 robot: RobotSpec = RobotSpec(), basis: BernsteinBasis = DEFAULT_BASIS):
        for name, value, cls in (("config", config, CostConfig), ("safety", safety, SafetyModel),
                                 ("robot", robot, RobotSpec)):
            if not isinstance(value, cls):
                raise ConfigError(f"CostFunction {name} must be a {cls.__name__}, got {value!r}")
        self.config, self.safety, self.robot, self.basis = config, safety, robot, basis
        self._Pddot = basis.torch_matrices(torch.float32)[2]  # (N, n+1)
        self._times = torch.as_tensor(basis.times, dtype=torch.float32)

    def reference_end(self, obs: Observation) -> torch.Tensor:
        """End of the reference line (2,): along `heading`, desired_speed * horizon long, capped at the goal distance."""
        heading = np.asarray(obs.heading, np.float64)
        norm = np.linalg.norm(heading)
        heading = heading / norm if norm > 1e-9 else np.array([1.0, 0.0])
        length = min(self.config.desired_speed * self.basis.horizon, float(np.linalg.norm(obs.goal)))
        return torch.as_tensor(heading * length, dtype=torch.float32)

    def scene(self, obs: Observation, obstacles: ObstacleSet | None = None) -> Scene:
        """The scene of a sanitized observation; `obstacles` defaults to every point and pedestrian of it."""
        obstacles = self.safety.obstacles(obs) if obstacles is None else obstacles
        return Scene(
            obstacles=obstacles,
            positions=obstacles.predict(self._times)[None],
            reference=torch.stack([torch.zeros(2), self.reference_end(obs)]),
            hinge_distance=self.safety.distance(obstacles, "projection", self.robot),
            free_distance=self.safety.free_distance(obstacles, self.robot, self._times),
            velocity=float(obs.velocity[0]),
        )

    def score(self, coeffs: torch.Tensor, residual: torch.Tensor, scene: Scene) -> torch.Tensor:
        """J (E,) of candidates coeffs (E, 2, n+1) with their projection residuals (E,)."""
        cfg = self.config
        positions = self.basis.positions_torch(coeffs)  # (E, N, 2)
        acc = torch.einsum("kn,edn->ekd", self._Pddot, coeffs)  # (E, N, 2)
        mask = scene.obstacles.mask[None]
        return (residual
                + cfg.w_smoothness * smoothness_cost(acc)
                + cfg.w_track * path_deviation(positions, scene.reference)
                + cfg.w_goal * goal_cost(positions, scene.reference[-1])
                + cfg.w_collision * collision_cost(positions, scene.positions, mask, scene.hinge_distance))

    def collision_free(self, coeffs: torch.Tensor, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
        """(free (E,) bool, clearance (E,) m): the smallest centre distance beyond the "free" one over the whole
        horizon against every obstacle of the scene; free where it is >= 0."""
        clearance = self.clearance_profile(coeffs, scene).amin(dim=1)  # (E,)
        return clearance >= 0, clearance

    def clearance_profile(self, coeffs: torch.Tensor, scene: Scene, slots: slice = slice(None)) -> torch.Tensor:
        """(E, N): at each basis time, the smallest centre distance beyond the "free" one over the obstacle slots
        `slots` (default: every one; +inf without obstacles)."""
        positions = self.basis.positions_torch(coeffs)  # (E, N, 2)
        obstacles, free, mask = scene.positions[:, slots], scene.free_distance[slots], scene.obstacles.mask[slots]
        if obstacles.shape[1] == 0:
            return positions.new_full(positions.shape[:2], float("inf"))
        gap = torch.sqrt(sq_dist(positions, obstacles)) - free.to(positions.dtype)[None]  # (E, O', N)
        return gap.masked_fill(~mask[None, :, None], float("inf")).amin(dim=1)

    def evasion(self, coeffs: torch.Tensor, scene: Scene) -> torch.Tensor:
        """(E,) evasion score: min over the times t <= evade_horizon of clearance(t) + evade_slack * t (m; with
        `evade_slack_points` False the slack applies to the pedestrians' clearance only);
        larger is better. A trajectory that keeps clear now and leaves a conflict for later scores above one that
        runs into it soon."""
        times = self._times.to(coeffs.dtype)
        keep = times <= self.safety.evade_horizon + 1e-9
        slack = self.safety.evade_slack * times[keep]  # (N',)
        if self.safety.evade_slack_points:
            return (self.clearance_profile(coeffs, scene)[:, keep] + slack).amin(dim=1)
        split = scene.obstacles.num_static
        points = self.clearance_profile(coeffs, scene, slice(0, split))[:, keep]  # (E, N')
        peds = self.clearance_profile(coeffs, scene, slice(split, None))[:, keep] + slack  # (E, N')
        return torch.minimum(points, peds).amin(dim=1)

    def stop(self, scene: Scene) -> torch.Tensor:
        """(2, n+1) the straight stop: braking at a_max from the current speed along +x, then standing."""
        v0, a = max(scene.velocity, 0.0), self.robot.a_max
        t = np.minimum(self.basis.times, v0 / a)
        path = np.stack([v0 * t - 0.5 * a * t**2, np.zeros_like(t)], axis=1)  # (N, 2)
        return torch.as_tensor(self.basis.fit(path), dtype=torch.float32)

    def escapes(self, scene: Scene) -> torch.Tensor:
        """(A, 2, n+1) the escape manoeuvres: from the current forward speed (turn rate 0), steer within the
        dynamic window (`baselines.common.pursuit_path`, the velocity baselines' unicycle) towards a heading of
        ESCAPE_HEADINGS degrees at ESCAPE_SPEEDS times v_max, fitted to the basis like the stop."""
        from crowdfm.planning.baselines.common import SteerConfig, pursuit_path  # common imports this module

        paths = []
        for speed in ESCAPE_SPEEDS:
            for heading in ESCAPE_HEADINGS:
                a = np.deg2rad(heading)
                desired = speed * self.robot.v_max * np.array([np.cos(a), np.sin(a)])
                paths.append(pursuit_path(lambda *_, d=desired: d, max(scene.velocity, 0.0), 0.0, SteerConfig(),
                                          self.robot, ESCAPE_DT, self.basis.times))  # (N, 2)
        return torch.as_tensor(self.basis.fit(np.stack(paths)), dtype=torch.float32)

    def select(self, coeffs: torch.Tensor, rank: torch.Tensor, scene: Scene) -> "Choice":
        """The selection rule of `cem` and the Crowd-FM planners. Tiers, first that has a candidate wins:
        "margin"  collision-free with clearance >= prefer (only when prefer > 0), best rank among them;
        "free"    collision-free, best rank;
        "evade"   none free and evade: the largest evasion score among the candidates, the escape manoeuvres
                  (with `escapes`) and the straight stop;
        "rank"    none free, no evade: the best rank."""
        free, clearance = self.collision_free(coeffs, scene)
        if bool(free.any()):
            tier, pool = "free", free
            if self.safety.prefer > 0:
                margin = free & (clearance >= self.safety.prefer)
                if bool(margin.any()):
                    tier, pool = "margin", margin
            return Choice(int(free_first(rank, pool)[0]), tier, free, clearance, coeffs)
        if not self.safety.evade:
            return Choice(int(free_first(rank, free)[0]), "rank", free, clearance, coeffs)
        extra = [self.escapes(scene)] if self.safety.escapes else []  # (A, 2, n+1)
        extra = torch.cat(extra + [self.stop(scene)[None]]).to(coeffs.dtype)  # (A + 1, 2, n+1): the stop is last
        options = torch.cat([coeffs, extra])  # (E + A + 1, 2, n+1)
        score = self.evasion(options, scene)
        best = int(torch.argmax(score))
        extra_free, extra_clearance = self.collision_free(extra, scene)
        return Choice(best, "evade", torch.cat([free, extra_free]), torch.cat([clearance, extra_clearance]), options)


@dataclass(frozen=True)
class Choice:
    """What `CostFunction.select` decided."""

    index: int
    """the chosen row of `candidates`"""
    tier: str
    """which rule decided: "margin", "free", "evade" or "rank" (see `CostFunction.select`)"""
    free: torch.Tensor
    """(E',) collision-free flags of `candidates`"""
    clearance: torch.Tensor
    """(E',) their clearance beyond the "free" distance over the horizon, m"""
    candidates: torch.Tensor
    """(E', 2, n+1) the candidates chosen from: the ones given, plus in the "evade" tier the escape manoeuvres (with
    `SafetyModel.escapes`) and the straight stop last"""

    def option(self, given: int) -> str:
        """What kind of row was chosen, of the `given` candidates passed to `select`: "candidate", "escape" (an
        escape manoeuvre) or "stop" (the straight stop, last in the "evade" tier)."""
        if self.index < given:
            return "candidate"
        return "stop" if self.tier == "evade" and self.index == len(self.candidates) - 1 else "escape"


# ---------------------------------------------------------------------------------------------- Plan.safe
def plan_safety(coeffs, obs: Observation, safety: SafetyModel = SafetyModel(), robot: RobotSpec = RobotSpec(),
                basis: BernsteinBasis = DEFAULT_BASIS, obstacles: ObstacleSet | None = None) -> tuple[bool, float]:
    """The one definition of `Plan.safe`: the chosen trajectory coeffs (2, n+1) (ego frame) keeps the world's
    contact distance (robot radius + body) from every point of `obs` and every tracked pedestrian predicted at
    constant velocity, at every basis time within `safety.safe_horizon` seconds. Returns (safe, clearance m);
    non-finite coefficients are unsafe. `obs` is sanitized here (NaN points and tracks dropped). `obstacles`:
    `safety.obstacles(obs)` when the caller has it already (a `Scene`'s), else built here."""
    c = np.asarray(coeffs, np.float64)
    if c.shape != (2, basis.num_coeffs) or not np.all(np.isfinite(c)):
        return False, float("-inf")
    obstacles = safety.obstacles(obs.sanitized(), None, None) if obstacles is None else obstacles
    keep = basis.times <= safety.safe_horizon + 1e-9
    times = torch.as_tensor(basis.times[keep])
    positions = torch.as_tensor((basis.P[keep] @ c.T)[None])  # (1, N', 2)
    xy = predict(obstacles.states.double(), times)[None]  # (1, O, N', 2)
    clearance = float(min_clearance(positions, xy, obstacles.mask[None], safety.distance(obstacles, "contact", robot)
                                    .double())[0])
    return clearance >= 0, clearance

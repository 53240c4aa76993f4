"""The pedestrians: PEDSIM's social-force model, vectorised (ARCHITECTURE.md "Simulator", data/README.md).

Per agent i the acceleration is the sum of
- desired force (v0_i e_i - v_i) / tau toward the current route target (waypoint, or a place in a queue);
- social force (Moussaid-Helbing 2009, as libpedsim computes it) from every neighbour within 10 m, and from the
  robot, whose position difference is divided by 2 (the DRL-VO fork: pedestrians react to the robot);
- obstacle force exp(-(d - r) / sigma) away from the nearest wall segment only;
- along-wall force: an agent stuck facing a wall is pushed along it (pedsim_simulator's AlongWallForce);
- group forces (gaze, coherence, repulsion; Moussaid et al. 2010 in pedsim_simulator's default, smoothed
  form) among members of a group, groups drawn from each cluster with sizes ~ Poisson(1.1) conditioned on >= 1;
- a small Gaussian random force;
- only with `robot_interaction="body"` (not PEDSIM; a separate benchmark track): a body force from the robot's
  disc, PEDSIM's obstacle force with the robot as the obstacle (see `robot_body_forces`);
- a body contact force (Helbing, Farkas & Vicsek 2000: contact_weight x overlap, along the centre line)
  between agents closer than two body radii. PEDSIM has none; its bounded social force lets dense crowds
  interpenetrate (centres 0.15 m apart in the paper worlds); set contact_weight=0 for pure PEDSIM.
Integration is semi-implicit Euler (velocity first, then position with the new velocity); speed is capped at
1.3 x the agent's desired speed. A guard that PEDSIM lacks keeps walls solid at any crowd density: a step that
would carry an agent across a wall is cancelled, and the velocity into the wall removed.

Route logic follows pedsim_simulator: an agent walks to its waypoint and moves on once inside the waypoint's
radius, cycling through its cluster's route. A queue entry sends it to the end of the line; once there it waits
in line (slot k stands k x spacing behind the head, against the queue direction); the agent at the head is
served for a Gamma(2, 0.5) s time (PEDSIM's Erlang draw) and then released to its next route entry.
Elders (type 3) stand still, as in pedsim_simulator.

pedsim_ros's other elements (scenario.py reads them):
- attractions: an agent that neither shops nor queues may start shopping at the closest attraction (pedsim_
  simulator's AgentStateMachine: probability 0.02 x strength x (1 - d / 7 m) x dt per step, or at once when a
  member of its group shops) and stops with probability 0.03 x dt per step (its group's other shoppers stop at
  the next step); while shopping it walks to points inside the attraction's rectangle instead of its route
  (`_update_shopping`) and feels no social (robot included), group or random force, as pedsim_ros's
  ShoppingPlanner switches them off. These draws happen only in worlds with attractions.
- sources: a <source> cluster spawns like an <agent> at the start and adds its n again every
  `Scenario.spawn_period` seconds (pedsim_ros's spawnCallback: adults, the same route), placed as below and
  also `spawn_robot_clearance` from the robot (`_spawn_sources`).
- sinks: an agent whose current route waypoint has behaviour 2 (sink) is removed (`valid` False) once it is
  inside the waypoint's radius after a move, instead of moving on (pedsim_simulator's Scene::moveAllAgents).
  Removed rows are dropped when they outnumber the live ones (`_compact`); `ids` follow each pedestrian.
In a world with none of them the crowd is exactly what it was before they existed (the same random draws).

Spawning: each agent draws up to SPAWN_ATTEMPTS uniform places in its cluster's box (grown by spawn_spacing
every 40 tries) and takes the first that is `spawn_spacing` from every agent placed before it, farther than
`radius` from every wall, in sight of the box centre and on the `WalkableArea` (free space reachable from the
robot's start or goal or a waypoint: not inside a pillar's outline, not outside the building). What cannot be
spawned is never dropped silently:
- a cluster whose box centre is not on the walkable area (inside a wall outline, outside the building or the
  map) raises ScenarioError naming the cluster (file line, index, position);
- more pedestrians than the walkable area can hold at spawn_spacing (hexagonal packing) raise ScenarioError;
- a cluster that is merely too crowded places agents until one of them finds no place: it and the cluster's
  later agents stay invalid (`valid` False, never simulated), and `spawn_report` counts them and says why in
  a warning (also issued as a RuntimeWarning).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from crowdfm.errors import ConfigError, CrowdFMError, ScenarioError
from crowdfm.robot import RobotSpec
from crowdfm.sim.global_path import OccupancyGrid
from crowdfm.sim.scenario import GRID_RESOLUTION, MAP_MARGIN, MAX_AGENTS, SINK, Scenario, check_size, nearest_walls

ELDER_TYPE = 3
ROBOT_INTERACTIONS = ("pedsim", "body")
"""how pedestrians feel the robot: "pedsim" as a social-force neighbour only (the DRL-VO fork of pedsim_ros,
the paper's crowd); "body" also as a solid disc (`robot_body_forces`)"""
_WALKING, _TO_QUEUE, _IN_QUEUE, _IDLE = 0, 1, 2, 3
SPAWN_ATTEMPTS = 400
"""places drawn per agent before it is given up"""
SPAWN_GROW_EVERY = 40
"""the spawn box grows by spawn_spacing on every side after this many failed places"""
WALKABLE_RESOLUTION = GRID_RESOLUTION
"""cell side of the walkable-area grid, m"""
WALKABLE_CLEARANCE = 0.15
"""walkable cells keep this far from the rasterised walls, m: wider than the rasterisation's error, so wall
outlines are closed on the grid, and closing no gap a pedestrian (0.4 m wide) could pass"""


@dataclass(frozen=True)
class CrowdConfig:
    tau: float = 0.5
    """desired-speed relaxation time, s"""
    speed_mean: float = 1.34
    """mean of the per-agent desired speed, m/s"""
    speed_std: float = 0.26
    """standard deviation of the desired speed, m/s"""
    speed_min: float = 0.4
    """desired speeds are clipped to at least this, m/s"""
    speed_max: float = 2.0
    """desired speeds are clipped to at most this, m/s"""
    max_speed_factor: float = 1.3
    """speed cap as a multiple of the agent's desired speed"""
    radius: float = 0.35
    """PEDSIM's agentRadius: the obstacle force acts on the distance to the wall minus this, m"""
    body_radius: float = 0.2
    """a pedestrian's body as the robot's sensors see it (the `radii` array), m"""
    contact_weight: float = 200.0
    """body contact force per metre of overlap of two bodies, m/s^2/m (not in PEDSIM; 0 turns it off)"""
    social_weight: float = 5.1
    """social force factor"""
    social_lambda: float = 2.0
    """relative importance of velocity vs position difference (lambda)"""
    social_gamma: float = 0.35
    """interaction range scale (gamma): B = gamma * |D|"""
    social_n: float = 2.0
    """angular interaction of the sideways term (n)"""
    social_n_prime: float = 3.0
    """angular interaction of the deceleration term (n')"""
    neighbour_range: float = 10.0
    """agents (and the robot) farther than this exert no social force, m"""
    robot_distance_scale: float = 2.0
    """the robot's position difference is divided by this in the social force (DRL-VO fork)"""
    obstacle_weight: float = 10.0
    """obstacle force factor"""
    obstacle_sigma: float = 0.2
    """obstacle force decay length, m"""
    along_wall_weight: float = 2.0
    """along-wall force factor"""
    along_wall_speed: float = 0.2
    """the along-wall force acts on agents slower than this, m/s"""
    along_wall_distance: float = 0.6
    """... closer to the nearest wall than this, m"""
    along_wall_angle: float = 20.0
    """... whose desired direction points within this angle of the wall, degrees"""
    group_size_lambda: float = 1.1
    """group sizes are Poisson(lambda) conditioned on >= 1, drawn within each cluster"""
    group_gaze_weight: float = 3.0
    """group gaze force factor"""
    group_coherence_weight: float = 2.0
    """group coherence force factor"""
    group_repulsion_weight: float = 1.0
    """group repulsion force factor"""
    group_overlap_distance: float = 0.5
    """group members closer than this repel each other, m"""
    random_weight: float = 0.1
    """standard deviation of the random force per axis, m/s^2"""
    queue_spacing: float = 0.8
    """distance between consecutive agents in a queue, m"""
    queue_join_radius: float = 1.0
    """an agent closer than this to the end of a line joins it, m"""
    queue_head_radius: float = 0.5
    """service starts once the agent at the head is this close to the queue position, m"""
    service_shape: float = 2.0
    """Gamma shape of the service time (PEDSIM: Erlang alpha 2)"""
    service_scale: float = 0.5
    """Gamma scale of the service time, s"""
    spawn_spacing: float = 0.6
    """minimum centre distance between spawned agents, m (at least WALKABLE_RESOLUTION); a crowded spawn box
    grows until they fit"""
    robot_interaction: str = "pedsim"
    """how pedestrians feel the robot, one of ROBOT_INTERACTIONS: "pedsim" (a social-force neighbour only,
    exactly PEDSIM / DRL-VO) or "body" (also the robot's disc as an obstacle: `robot_body_forces`)"""
    body_weight: float = 1.0
    """"body": force factor of the robot's disc, m/s^2 (PEDSIM's walls: 10; calibrated, see robot_body_forces)"""
    body_sigma: float = 0.1
    """"body": decay length of the robot-disc force, m (PEDSIM's walls: 0.2; calibrated, see robot_body_forces)"""
    body_range: float = 1.0
    """"body": no robot-disc force on pedestrians whose centre is farther than this from the disc, m (there
    the calibrated force is 1.5e-3 m/s^2, a sixtieth of the random force)"""
    shop_probability: float = 0.02
    """chance per second and unit of attraction strength that an agent at the closest attraction's centre
    starts shopping there (pedsim_ros's baseProbability); it falls linearly to 0 at shop_range"""
    shop_range: float = 7.0
    """agents farther than this from the closest attraction's centre are not attracted, m"""
    shop_leave_probability: float = 0.03
    """chance per second that a shopping agent stops shopping"""
    shop_dwell: float = 15.0
    """s a shopping agent stays within shop_reach_distance of its point before it picks another (pedsim_ros's
    waitTime; its test `timeReached - sceneTime >= waitTime` never holds, so there an agent keeps its first point:
    set 1e9 for that)"""
    shop_point_radius: float = 0.5
    """a shopping agent closer than this to its point stops there (the radius of pedsim_ros's helper waypoint), m"""
    shop_reach_distance: float = 1.0
    """the dwell time runs while a shopping agent is this close to its point, m"""
    shop_offset_std: float = 4.0
    """standard deviation of the distance from one shopping point to the next, m (offsets shorter than
    sqrt(2) m keep the point)"""
    spawn_robot_clearance: float = 1.0
    """pedestrians added by a source during an episode keep at least this centre distance from the robot, m (not
    in pedsim_ros, which places them anywhere in the box, on the robot too)"""

    def __post_init__(self):
        if not (isinstance(self.robot_interaction, str) and self.robot_interaction in ROBOT_INTERACTIONS):
            raise ConfigError(f"CrowdConfig.robot_interaction must be one of {', '.join(ROBOT_INTERACTIONS)}, "
                              f"got {self.robot_interaction!r}")
        non_negative = {"speed_std", "random_weight", "social_weight", "obstacle_weight", "along_wall_weight",
                        "group_gaze_weight", "group_coherence_weight", "group_repulsion_weight",
                        "group_size_lambda", "along_wall_speed", "along_wall_distance", "along_wall_angle",
                        "group_overlap_distance", "speed_min", "contact_weight", "body_weight",
                        "shop_probability", "shop_leave_probability", "shop_dwell", "shop_offset_std",
                        "spawn_robot_clearance"}
        for f in fields(self):
            if f.name == "robot_interaction":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ConfigError(f"CrowdConfig.{f.name} must be a number, got {v!r}")
            ok = np.isfinite(v) and (v >= 0 if f.name in non_negative else v > 0)
            if not ok:
                need = "non-negative" if f.name in non_negative else "positive"
                raise ConfigError(f"CrowdConfig.{f.name} must be a {need} finite number, got {v!r}")
        if self.speed_min > self.speed_max:
            raise ConfigError(f"CrowdConfig.speed_min={self.speed_min} exceeds speed_max={self.speed_max}")
        if self.spawn_spacing < WALKABLE_RESOLUTION:
            raise ConfigError(f"CrowdConfig.spawn_spacing must be >= {WALKABLE_RESOLUTION} m, got {self.spawn_spacing!r}")
        if self.max_speed_factor < 1:
            raise ConfigError(f"CrowdConfig.max_speed_factor must be >= 1, got {self.max_speed_factor}")


# ------------------------------------------------------------------------------------------------- forces
def social_force_pairs(diff: np.ndarray, vel_diff: np.ndarray, config: CrowdConfig) -> np.ndarray:
    """Moussaid-Helbing social force on agent i from j, unweighted, for K pairs at once.

    diff: (K, 2) p_j - p_i (already scaled for the robot); vel_diff: (K, 2) v_i - v_j. Returns (K, 2).
    Written per component: this is the hot loop of the simulator.
    """
    dx, dy = diff[:, 0], diff[:, 1]
    dist = np.sqrt(dx * dx + dy * dy)  # (K,)
    inv = 1.0 / np.maximum(dist, 1e-12)
    ex, ey = dx * inv, dy * inv  # direction to the other
    ix = config.social_lambda * vel_diff[:, 0] + ex  # interaction vector D
    iy = config.social_lambda * vel_diff[:, 1] + ey
    length = np.sqrt(ix * ix + iy * iy)
    inv = 1.0 / np.maximum(length, 1e-12)
    tx, ty = ix * inv, iy * inv  # interaction direction t
    theta = np.arctan2(tx * ey - ty * ex, tx * ex + ty * ey)  # signed angle from t to e
    b = np.maximum(config.social_gamma * length, 1e-12)  # B = gamma |D|
    decay = -dist / b
    bt = b * theta
    velocity_amount = -np.exp(decay - (config.social_n_prime * bt) ** 2)
    angle_amount = np.where(theta >= 0, -1.0, 1.0) * np.exp(decay - (config.social_n * bt) ** 2)
    # force = velocity_amount * t + angle_amount * leftnormal(t), leftnormal(t) = (-ty, tx)
    return np.stack([velocity_amount * tx - angle_amount * ty, velocity_amount * ty + angle_amount * tx], axis=1)


def _sum_by(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) float sums of the rows of values (K, 2) grouped by index (K,)."""
    return np.stack([np.bincount(index, values[:, k], minlength=n) for k in (0, 1)], axis=1).astype(np.float64)


def neighbour_pairs(positions: np.ndarray, radius: float, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directed pairs (i (K,), j (K,)) of distinct active agents (positions (P, 2), active (P,)) within
    `radius`; each unordered pair appears in both directions."""
    idx = np.flatnonzero(active)
    if len(idx) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pairs = cKDTree(positions[idx]).query_pairs(radius, output_type="ndarray")  # (K/2, 2)
    return idx[np.concatenate([pairs[:, 0], pairs[:, 1]])], idx[np.concatenate([pairs[:, 1], pairs[:, 0]])]


def social_forces(
    positions: np.ndarray,
    velocities: np.ndarray,
    config: CrowdConfig,
    active: np.ndarray | None = None,
    robot_position=None,
    robot_velocity=None,
    pairs: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Weighted social force (P, 2) on every agent from every active neighbour within range (and the robot).

    positions, velocities: (P, 2); active: (P,) bool, inactive agents neither feel nor exert a force;
    pairs: the `neighbour_pairs` of these positions, if already known.
    """
    n = len(positions)
    active = np.ones(n, dtype=bool) if active is None else active
    i, j = neighbour_pairs(positions, config.neighbour_range, active) if pairs is None else pairs
    f = social_force_pairs(positions[j] - positions[i], velocities[i] - velocities[j], config)  # (K, 2)
    force = _sum_by(i, f, n)  # (P, 2)
    if robot_position is not None:
        rp = np.asarray(robot_position, dtype=np.float64)
        rv = np.zeros(2) if robot_velocity is None else np.asarray(robot_velocity, dtype=np.float64)
        diff = rp[None] - positions  # (P, 2)
        k = np.flatnonzero(active & (np.linalg.norm(diff, axis=1) <= config.neighbour_range))
        force[k] += social_force_pairs(diff[k] / config.robot_distance_scale, velocities[k] - rv, config)
    return config.social_weight * force


def contact_forces(
    positions: np.ndarray, radii: np.ndarray, pairs: tuple[np.ndarray, np.ndarray], weight: float
) -> np.ndarray:
    """Weighted body contact force (P, 2): weight x overlap away from each overlapping neighbour.

    positions (P, 2), radii (P,); pairs: directed `neighbour_pairs`."""
    i, j = pairs
    diff = positions[i] - positions[j]  # (K, 2) away from the other
    dist = np.linalg.norm(diff, axis=1)
    overlap = radii[i] + radii[j] - dist
    touch = overlap > 0
    push = weight * overlap[touch, None] * diff[touch] / np.maximum(dist[touch], 1e-12)[:, None]
    return _sum_by(i[touch], push, len(positions))


def robot_body_forces(
    positions: np.ndarray, robot_position, config: CrowdConfig, active: np.ndarray | None = None,
    robot_radius: float = RobotSpec().radius,
) -> np.ndarray:
    """Weighted force (P, 2) of the robot's disc on every agent (the "body" crowd): PEDSIM's obstacle force
    with the disc's nearest point as the obstacle point,

        f_i = body_weight * exp(-(d_i - radius) / body_sigma) * (p_i - c) / |p_i - c|,
        d_i = max(|p_i - c| - robot_radius, 0)      (distance from the disc; 0 inside it),

    c the robot's centre and `radius` PEDSIM's agentRadius (0.35 m), as for walls. It points straight away from
    the robot's centre, is bounded by body_weight * exp(radius / body_sigma), and is zero for agents farther than
    body_range from the disc (and for inactive ones, and at the centre itself, where no direction exists).

    Calibration (bench/bench_standing.py, tests/sim/test_crowd_body.py): PEDSIM's wall values (weight 10, sigma
    0.2) hold pedestrians 0.9 m from a standing robot and scatter them from a moving one (too lenient: even the
    straight-to-goal planner succeeds 16/16 in lobby_35). The defaults, weight 1 and sigma 0.1, make it a
    short-range cushion: 4.5 m/s^2 at contact (0.5 m centre distance), 0.37 at 0.75 m, 0.03 at 1 m; against a
    pedestrian's full desired force v0 / tau = 2.68 m/s^2 it balances at 0.65 + 0.1 ln(1 / 2.68) = 0.55 m, so a
    pedestrian does not walk into the robot, but one pushed by others, or squeezing past it beside a wall
    (PEDSIM's wall force, agentRadius 0.35 m, balances it at 0.50 m in a 2 m corridor), may touch it, and a
    robot that drives into people is not dodged. The straight-to-goal planner in lobby_35, seeds 1008-1023:
    PEDSIM 11/16, weight 1 11/16, weight 3 16/16 (lenient). A standing robot in freiburg_35 touched within 10 s
    (seeds 100-105, 35 trials): PEDSIM 10, weight 0.3 6, weight 1, 3 or 10 (sigma 0.1 or 0.2) 0.

    positions (P, 2); robot_position (2,); active (P,) bool; robot_radius: the robot's disc (`RobotSpec.radius`)."""
    active = np.ones(len(positions), dtype=bool) if active is None else active
    away = positions - np.asarray(robot_position, dtype=np.float64)[None]  # (P, 2)
    centre = np.sqrt(away[:, 0] ** 2 + away[:, 1] ** 2)  # (P,)
    disc = np.maximum(centre - robot_radius, 0.0)  # (P,) distance from the disc
    near = active & (disc <= config.body_range) & (centre > 0)
    amount = np.zeros(len(positions))
    amount[near] = config.body_weight * np.exp(-(disc[near] - config.radius) / config.body_sigma)
    away[near] /= centre[near, None]
    return np.where(near[:, None], amount[:, None] * away, 0.0)


def obstacle_forces(positions: np.ndarray, nearest: tuple, config: CrowdConfig) -> np.ndarray:
    """Weighted force (P, 2) pushing each agent away from its nearest wall segment (libpedsim).

    nearest: `nearest_walls(positions, walls)` (index, closest point, distance)."""
    _, closest, dist = nearest
    away = (positions - closest) / np.maximum(dist, 1e-12)[:, None]
    amount = np.exp(-(dist - config.radius) / config.obstacle_sigma)
    return config.obstacle_weight * amount[:, None] * away


def segments_cross(p0: np.ndarray, p1: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """(P,) whether the motion p0 -> p1 (P, 2) properly crosses any wall segment (W, 4); many motions are
    taken in chunks of about 2^20 motion-wall pairs (bounded memory, same result)."""
    chunk = max(1, (1 << 20) // max(len(walls), 1))
    if len(p0) > chunk:
        return np.concatenate([segments_cross(p0[i:i + chunk], p1[i:i + chunk], walls)
                               for i in range(0, len(p0), chunk)])

    def orient(a, b, c):
        ab, ac = b - a, c - a
        return np.sign(ab[..., 0] * ac[..., 1] - ab[..., 1] * ac[..., 0])

    q0, q1 = walls[None, :, :2], walls[None, :, 2:]  # (1, W, 2)
    a0, a1 = p0[:, None], p1[:, None]  # (P, 1, 2)
    cross = (orient(a0, a1, q0) * orient(a0, a1, q1) < 0) & (orient(q0, q1, a0) * orient(q0, q1, a1) <= 0)
    return cross.any(axis=1)


def _smallest_stable(values: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k smallest of values (n,): the set of the first k of a stable argsort, in O(n)."""
    if k >= len(values):
        return np.arange(len(values))
    if k <= 0:
        return np.zeros(0, dtype=np.int64)
    threshold = values[np.argpartition(values, k - 1)[:k]].max()
    ties = np.flatnonzero(values <= threshold)  # ascending: a stable sort of them keeps index order
    return ties[np.argsort(values[ties], kind="stable")[:k]]


# ------------------------------------------------------------------------------------------------ spawning
@dataclass(frozen=True, eq=False)
class WalkableArea:
    """Where pedestrians may spawn: the cells of a WALKABLE_RESOLUTION grid over the scenario's bounds (plus
    MAP_MARGIN) that keep WALKABLE_CLEARANCE from the walls and are 4-connected to a seed: the robot's start
    or goal, or a waypoint or queue (an occupied seed counts through its nearest free cell). Without seeds
    every free cell is walkable."""

    grid: OccupancyGrid
    """the rasterised walls, inflated by WALKABLE_CLEARANCE"""
    walkable: np.ndarray
    """(nx, ny) bool"""

    @classmethod
    def of(cls, scenario: Scenario, walls: np.ndarray) -> "WalkableArea":
        """The walkable area of `scenario`, whose walls are `walls` (W, 4)."""
        xmin, ymin, xmax, ymax = scenario.bounds
        m = MAP_MARGIN
        grid = OccupancyGrid.from_walls(walls, (xmin - m, ymin - m, xmax + m, ymax + m),
                                        resolution=WALKABLE_RESOLUTION, inflation=WALKABLE_CLEARANCE)
        free = ~grid.occupied  # (nx, ny)
        labels, _ = ndimage.label(free)  # (nx, ny) 0 on occupied cells
        seeds = [p for p in (scenario.start, scenario.goal) if p is not None]
        seeds += [(w.x, w.y) for w in scenario.waypoints.values()] + [(q.x, q.y) for q in scenario.queues.values()]
        if not seeds:
            return cls(grid, free)
        cells = grid.cell_of(np.asarray(seeds, dtype=np.float64).reshape(-1, 2))  # (S, 2)
        if not free[cells[:, 0], cells[:, 1]].all() and free.any():
            nearest = ndimage.distance_transform_edt(~free, return_distances=False, return_indices=True)
            cells = nearest[:, cells[:, 0], cells[:, 1]].T  # (S, 2) nearest free cells
        reached = np.setdiff1d(labels[cells[:, 0], cells[:, 1]], [0])
        return cls(grid, np.isin(labels, reached))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(K,) bool: the points (K, 2) lie on walkable cells (False off the grid)."""
        cells = np.floor((points - self.grid.origin) / self.grid.resolution).astype(np.int64)  # (K, 2)
        inside = np.all((cells >= 0) & (cells < self.grid.shape), axis=1)
        out = np.zeros(len(points), dtype=bool)
        out[inside] = self.walkable[cells[inside, 0], cells[inside, 1]]
        return out

    @property
    def area(self) -> float:
        """walkable area, m^2"""
        return float(self.walkable.sum()) * self.grid.resolution ** 2


class _SpacingGrid:
    """Spawned positions hashed into cells of side `spacing` over `area`'s grid, so that "is any placed agent
    nearer than spacing?" looks at 3 x 3 cells. A cell holds at most 4 points spaced that far apart."""

    SLOTS = 4

    def __init__(self, area: WalkableArea, spacing: float):
        self.origin, self.spacing = np.asarray(area.grid.origin), spacing
        extent = np.array(area.grid.shape) * area.grid.resolution
        shape = np.ceil(extent / spacing).astype(np.int64) + 3  # empty cells of margin on every side
        self.points = np.full((*shape, self.SLOTS, 2), np.inf)  # (cx, cy, SLOTS, 2) inf: empty slot
        self.used = np.zeros(shape, dtype=np.int64)  # (cx, cy) slots taken

    def _cell(self, points: np.ndarray) -> np.ndarray:
        return np.floor((points - self.origin) / self.spacing).astype(np.int64) + 1  # (K, 2)

    def clear(self, points: np.ndarray) -> np.ndarray:
        """(K,) bool: no placed point within `spacing` of each of `points` (K, 2), which lie on the grid."""
        c = self._cell(points)  # (K, 2)
        off = np.arange(-1, 2)
        near = self.points[c[:, 0, None, None] + off[:, None], c[:, 1, None, None] + off]  # (K, 3, 3, SLOTS, 2)
        d = near - points[:, None, None, None]
        return ~np.any(np.sqrt(np.sum(d * d, axis=-1)) < self.spacing, axis=(1, 2, 3))

    def add(self, point: np.ndarray) -> None:
        ix, iy = self._cell(point[None])[0]
        self.points[ix, iy, self.used[ix, iy]] = point
        self.used[ix, iy] += 1


@dataclass(frozen=True)
class SpawnReport:
    """How many pedestrians a Crowd was asked for and how many it placed (for results.json)."""

    requested: int
    """pedestrians the scenario asks for (the sum of its clusters' n)"""
    spawned: int
    """pedestrians placed (`valid` True); the others never enter the simulation"""
    clusters: tuple[tuple[int, int], ...]
    """(requested, spawned) per cluster, in the order of `scenario.agents`"""
    warnings: tuple[str, ...]
    """one line per cluster that could not place all of its pedestrians"""

    def as_dict(self) -> dict:
        return {"requested": self.requested, "spawned": self.spawned,
                "clusters": [list(c) for c in self.clusters], "warnings": list(self.warnings)}


def _cluster_name(scenario: Scenario, index: int) -> str:
    c = scenario.agents[index]
    line = f":{c.line}" if c.line else ""
    return f"{scenario.source}{line}: <{'source' if c.spawning else 'agent'}> cluster {index} at ({c.x:g}, {c.y:g})"


# -------------------------------------------------------------------------------------------------- crowd
class _KeepApart:
    """Where a source's new pedestrian may not stand: within `spacing` of a live agent (a KD-tree of them) or of one
    placed before it, or within a disc (centre (2,), radius) around the robot. (`_SpacingGrid` cannot hold the live
    agents: they may stand closer than `spacing`, more than its slots per cell.)"""

    def __init__(self, points: np.ndarray, spacing: float, disc: tuple[np.ndarray, float] | None = None):
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)  # (N, 2)
        self.tree = cKDTree(points) if len(points) else None
        self.placed = np.zeros((0, 2))  # (M, 2) placed since, few
        self.spacing, self.disc = spacing, disc

    def clear(self, points: np.ndarray) -> np.ndarray:
        """(K,) bool: each of `points` (K, 2) is `spacing` from every point held and outside the disc."""
        ok = np.ones(len(points), dtype=bool)
        if self.tree is not None:
            ok &= self.tree.query(points, distance_upper_bound=self.spacing)[0] >= self.spacing
        d = points[:, None] - self.placed[None]  # (K, M, 2)
        ok &= ~np.any(np.sqrt(np.sum(d * d, axis=-1)) < self.spacing, axis=1)
        if self.disc is not None:
            ok &= np.linalg.norm(points - self.disc[0], axis=1) >= self.disc[1]
        return ok

    def add(self, point: np.ndarray) -> None:
        self.placed = np.concatenate([self.placed, point[None]])


_PER_AGENT = ("cluster", "types", "desired_speeds", "radii", "positions", "velocities", "valid", "groups", "leg",
              "completed", "status", "ids", "shop", "shop_target", "shop_since", "shop_lose")
"""the Crowd's arrays with one row per agent (appended to by sources, compacted after sinks)"""
SPAWN_EPS = 1e-9
"""tolerance on the accumulated time when a source's spawn is due, s"""
COMPACT_MIN = 256
"""rows of removed agents kept before the arrays are compacted (then whenever they outnumber the live ones)"""


class Crowd:
    """The pedestrians of a scenario. Arrays, one row per agent (P: the pedestrians asked for at the start; a
    source appends rows, and after a sink removed many the removed rows are dropped): `positions (P, 2)`,
    `velocities (P, 2)`, `radii (P,)`, `desired_speeds (P,)`, `valid (P,)` (False for an agent that found no free
    spawn place, or that a sink removed: it is out of the simulation), `ids (P,)` (a number per pedestrian, never
    reused: frames and traces follow a pedestrian by it), `types (P,)`, `groups (P,)` group id, `completed (P,)`
    route entries reached, `shop (P,)` the attraction an agent shops at (-1: none), `time` in s.
    `spawn_report` (SpawnReport) counts the agents asked for and placed at the start; `entered` and `removed`
    count those a source added and a sink removed since."""

    def __init__(
        self, scenario: Scenario, rng: np.random.Generator | int | None = None, config: CrowdConfig = CrowdConfig()
    ):
        check_size(scenario)  # before anything of the crowd's size is allocated
        self.scenario = scenario
        self.config = config
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.walls = np.asarray(scenario.walls, dtype=np.float64).reshape(-1, 4)  # (W, 4)
        self.time = 0.0
        self._build_routes()
        count = len(self.cluster)
        self.types = np.array([scenario.agents[c].type for c in self.cluster], dtype=np.int64)  # (P,)
        speeds = self.rng.normal(config.speed_mean, config.speed_std, count)
        self.desired_speeds = np.clip(speeds, config.speed_min, config.speed_max)  # (P,)
        self.desired_speeds[self.types == ELDER_TYPE] = 0.0
        self.radii = np.full(count, config.body_radius)  # (P,)
        self.positions, self.valid = self._spawn()  # (P, 2), (P,)
        self.velocities = np.zeros((count, 2))  # (P, 2)
        self.groups, self._next_group = self._make_groups()  # (P,)
        self.leg = np.zeros(count, dtype=np.int64)  # (P,) index into the agent's route
        self.completed = np.zeros(count, dtype=np.int64)  # (P,) route entries reached so far
        self.status = np.full(count, _IDLE)
        self.ids = np.arange(count, dtype=np.int64)  # (P,)
        self._next_id = count
        self.shop = np.full(count, -1, dtype=np.int64)  # (P,) attraction index, -1: not shopping
        self.shop_target = np.zeros((count, 2))  # (P, 2) the point a shopping agent walks to
        self.shop_since = np.full(count, np.nan)  # (P,) when it came within shop_reach_distance of it (NaN: not yet)
        self.shop_lose = np.zeros(count, dtype=bool)  # (P,) a group member stopped shopping: stop at the next step
        self.queue_lines: list[list[int]] = [[] for _ in self.queue_pos]
        self.service_end = np.full(len(self.queue_pos), np.inf)  # (Q,)
        self._enter_leg(np.arange(count))
        self._sources = [ci for ci, c in enumerate(scenario.agents) if c.spawning and c.n > 0]
        self._next_spawn = scenario.spawn_period
        self.entered = 0
        """pedestrians a source added during the episode"""
        self.removed = 0
        """pedestrians a sink removed"""
        self.spawn_missed = np.zeros(len(scenario.agents), dtype=np.int64)
        """(C,) per cluster, pedestrians a source could not add (no free place, or the MAX_AGENTS limit)"""

    # ---------------------------------------------------------------------------------------- set-up
    def _build_routes(self) -> None:
        sc = self.scenario
        wp_ids = {w: k for k, w in enumerate(sc.waypoints)}
        q_ids = {q: k for k, q in enumerate(sc.queues)}
        self.waypoint_pos = np.array([[w.x, w.y] for w in sc.waypoints.values()]).reshape(-1, 2)  # (N_wp, 2)
        self.waypoint_r = np.array([w.r for w in sc.waypoints.values()])  # (N_wp,)
        self.waypoint_sink = np.array([w.behaviour == SINK for w in sc.waypoints.values()], dtype=bool)  # (N_wp,)
        self.queue_pos = np.array([[q.x, q.y] for q in sc.queues.values()]).reshape(-1, 2)  # (Q, 2)
        ang = np.deg2rad([q.direction for q in sc.queues.values()])
        self.queue_back = -np.stack([np.cos(ang), np.sin(ang)], axis=-1).reshape(-1, 2)  # (Q, 2) line grows here
        attractions = list(sc.attractions.values())
        self.attraction_pos = np.array([[a.x, a.y] for a in attractions]).reshape(-1, 2)  # (A, 2) centres
        self.attraction_half = np.array([[a.width / 2, a.height / 2] for a in attractions]).reshape(-1, 2)  # (A, 2)
        self.attraction_strength = np.array([a.strength for a in attractions], dtype=np.float64)  # (A,)
        self._attraction_tree = cKDTree(self.attraction_pos) if attractions else None
        self.cluster = np.repeat(np.arange(len(sc.agents)), [c.n for c in sc.agents])  # (P,)
        longest = max([len(c.route) for c in sc.agents], default=0)
        self.route_kind = np.full((len(sc.agents), max(longest, 1)), -1)  # (C, R) 0 waypoint, 1 queue
        self.route_target = np.zeros((len(sc.agents), max(longest, 1)), dtype=np.int64)  # (C, R)
        self.route_len = np.array([len(c.route) for c in sc.agents], dtype=np.int64)  # (C,)
        for ci, c in enumerate(sc.agents):
            for k, (kind, ref) in enumerate(c.route):
                self.route_kind[ci, k] = 0 if kind == "waypoint" else 1
                self.route_target[ci, k] = wp_ids[ref] if kind == "waypoint" else q_ids[ref]

    def _spawn(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (P, 2) and valid (P,): see the module docstring ("Spawning"). Sets `spawn_report` and
        `area` (the WalkableArea)."""
        cfg, sc = self.config, self.scenario
        self.area = area = WalkableArea.of(sc, self.walls)
        self._check_room(area)
        taken = _SpacingGrid(area, cfg.spawn_spacing)
        positions = np.zeros((len(self.cluster), 2))  # (P, 2)
        valid = np.zeros(len(self.cluster), dtype=bool)  # (P,)
        full = np.zeros(len(sc.agents), dtype=bool)  # (C,) a cluster one of whose agents found no place
        for p, ci in enumerate(self.cluster):
            if full[ci]:  # its box has no room left: the cluster's later agents are not tried
                continue
            place = self._find_place(ci, area, taken)
            if place is not None:
                positions[p], valid[p] = place, True
                taken.add(place)
            full[ci] = place is None
        self._report(valid)
        return positions, valid

    def _find_place(self, ci: int, area: WalkableArea, taken) -> np.ndarray | None:
        """A place (2,) for a new agent of cluster `ci`: the first of up to SPAWN_ATTEMPTS uniform draws in its
        box (grown by spawn_spacing every SPAWN_GROW_EVERY tries) on the walkable area, `taken.clear`, farther
        than `radius` from every wall and in sight of the box centre; None when none is."""
        cfg, c = self.config, self.scenario.agents[ci]
        centre, half = np.array([c.x, c.y]), np.array([c.dx, c.dy]) / 2
        attempt, batch = 0, 4
        while attempt < SPAWN_ATTEMPTS:
            # draw a batch of tries at once; keep the generator where one-by-one drawing would leave it
            m = min(batch, SPAWN_ATTEMPTS - attempt)
            state = self.rng.bit_generator.state
            grow = cfg.spawn_spacing * (np.arange(attempt, attempt + m) // SPAWN_GROW_EVERY)  # (m,)
            cand = centre + self.rng.uniform(-1, 1, (m, 2)) * (half + grow[:, None])  # (m, 2)
            ok = area.contains(cand)
            ok[ok] = taken.clear(cand[ok])
            if len(self.walls) and ok.any():
                k = np.flatnonzero(ok)
                ok[k] = (nearest_walls(cand[k], self.walls)[2] > cfg.radius) & ~segments_cross(
                    np.repeat(centre[None], len(k), axis=0), cand[k], self.walls)
            if ok.any():
                first = int(np.argmax(ok))
                self.rng.bit_generator.state = state
                self.rng.uniform(-1, 1, (first + 1, 2))  # the tries up to the one taken
                return cand[first]
            attempt, batch = attempt + m, batch * 4
        return None

    def _check_room(self, area: WalkableArea) -> None:
        """Raise ScenarioError for a cluster whose box centre is off the walkable area, or for more pedestrians
        than the walkable area holds at spawn_spacing (hexagonal packing)."""
        sc, spacing = self.scenario, self.config.spawn_spacing
        for ci, c in enumerate(sc.agents):
            if c.n and not area.contains(np.array([[c.x, c.y]]))[0]:
                raise ScenarioError(
                    f"{_cluster_name(sc, ci)} with n={c.n}: its spawn box centre is not on the walkable area "
                    f"(inside a wall outline, or outside the building or the map: not reachable from the robot's "
                    f"start, goal or a waypoint)"
                )
        capacity = int(area.area * 2 / (np.sqrt(3) * spacing ** 2))
        if len(self.cluster) > capacity:
            raise ScenarioError(
                f"scenario {sc.name} ({sc.source}) asks for {len(self.cluster)} pedestrians, but its walkable "
                f"area of {area.area:.0f} m^2 holds at most {capacity} at spawn_spacing {spacing:g} m"
            )

    def _report(self, valid: np.ndarray) -> None:
        """Set `spawn_report` from `valid` (P,) and warn about every cluster that is short of pedestrians."""
        sc = self.scenario
        per_cluster = tuple((c.n, int(valid[self.cluster == ci].sum())) for ci, c in enumerate(sc.agents))
        notes = tuple(
            f"{_cluster_name(sc, ci)}: placed {got} of {want} pedestrians; no free place {self.config.spawn_spacing:g} "
            f"m from the others within {self.config.spawn_spacing * (SPAWN_ATTEMPTS // SPAWN_GROW_EVERY - 1):g} m "
            f"around its {sc.agents[ci].dx:g} x {sc.agents[ci].dy:g} m box after {SPAWN_ATTEMPTS} tries each"
            for ci, (want, got) in enumerate(per_cluster) if got < want
        )
        for note in notes:
            warnings.warn(note, RuntimeWarning, stacklevel=4)
        self.spawn_report = SpawnReport(len(valid), int(valid.sum()), per_cluster, notes)

    def _make_groups(self) -> tuple[np.ndarray, int]:
        """Group id per agent (P,) and the next free id: within each cluster, sizes ~ Poisson(lambda) | >= 1
        (`_divide`)."""
        groups = np.arange(len(self.cluster))
        next_id = 0
        for ci in range(len(self.scenario.agents)):
            next_id = self._divide(np.flatnonzero((self.cluster == ci) & self.valid), groups, next_id)
        return groups, next_id

    def _divide(self, free: np.ndarray, groups: np.ndarray, next_id: int) -> int:
        """Divide the agents `free` (ascending indices, one cluster's) into groups: sizes ~ Poisson(lambda) | >= 1,
        a leader and its nearest unassigned mates form a group (pedsim_simulator's AgentGroup::divideAgents).
        Writes their ids, from `next_id` on, into `groups` (P,); returns the next free id."""
        while len(free):
            size = 0
            while size == 0:
                size = int(self.rng.poisson(self.config.group_size_lambda))
            rest = free[1:]
            dist = np.linalg.norm(self.positions[rest] - self.positions[free[0]], axis=1)  # (F - 1,)
            chosen = np.zeros(len(rest), dtype=bool)
            chosen[_smallest_stable(dist, size - 1)] = True
            groups[free[0]] = groups[rest[chosen]] = next_id
            next_id += 1
            free = rest[~chosen]
        return next_id

    # ------------------------------------------------------------------------- sources and sinks
    def _spawn_sources(self, robot_position) -> None:
        """Every source adds its n pedestrians (adults, as pedsim_ros's spawnCallback) in its box, with its route,
        placed as at the start (`_find_place`) `spawn_spacing` from the live agents and `spawn_robot_clearance` from
        the robot, and divided into groups; the live count stays within MAX_AGENTS. What cannot be placed is
        counted in `spawn_missed` (a warning the first time per source)."""
        cfg, sc = self.config, self.scenario
        disc = None if robot_position is None else (np.asarray(robot_position, np.float64), cfg.spawn_robot_clearance)
        for ci in self._sources:
            want = sc.agents[ci].n
            n = max(0, min(want, MAX_AGENTS - int(self.valid.sum())))
            if n == 0:
                self._missed(ci, want, f"the live pedestrians are at the limit of {MAX_AGENTS}")
                continue
            speeds = np.clip(self.rng.normal(cfg.speed_mean, cfg.speed_std, n), cfg.speed_min, cfg.speed_max)  # (n,)
            taken = _KeepApart(self.positions[self.valid], cfg.spawn_spacing, disc)
            places = []
            for _ in range(n):
                place = self._find_place(ci, self.area, taken)
                if place is None:
                    break
                places.append(place)
                taken.add(place)
            if len(places) < want:
                self._missed(ci, want - len(places), f"no free place {cfg.spawn_spacing:g} m from the others and "
                             f"{cfg.spawn_robot_clearance:g} m from the robot" if len(places) < n else
                             f"the live pedestrians are at the limit of {MAX_AGENTS}")
            if places:
                rows = self._append(ci, np.array(places), speeds[:len(places)])
                self._next_group = self._divide(rows, self.groups, self._next_group)
                self._enter_leg(rows)
                self.entered += len(rows)

    def _missed(self, ci: int, count: int, why: str) -> None:
        if self.spawn_missed[ci] == 0:
            warnings.warn(f"{_cluster_name(self.scenario, ci)}: at t = {self.time:.2f} s {count} of its "
                          f"{self.scenario.agents[ci].n} new pedestrians were not added: {why} (further misses of "
                          "this source are only counted)", RuntimeWarning, stacklevel=5)
        self.spawn_missed[ci] += count

    def _append(self, ci: int, positions: np.ndarray, speeds: np.ndarray) -> np.ndarray:
        """Append agents of cluster `ci` at `positions` (K, 2) with desired `speeds` (K,), standing, adults, at the
        start of the route; returns their rows (K,)."""
        k, p = len(positions), len(self.positions)
        new = {"cluster": np.full(k, ci), "types": np.zeros(k, dtype=np.int64), "desired_speeds": speeds,
               "radii": np.full(k, self.config.body_radius), "positions": positions, "velocities": np.zeros((k, 2)),
               "valid": np.ones(k, dtype=bool), "groups": np.arange(p, p + k), "leg": np.zeros(k, dtype=np.int64),
               "completed": np.zeros(k, dtype=np.int64), "status": np.full(k, _IDLE),
               "ids": np.arange(self._next_id, self._next_id + k), "shop": np.full(k, -1, dtype=np.int64),
               "shop_target": np.zeros((k, 2)), "shop_since": np.full(k, np.nan),
               "shop_lose": np.zeros(k, dtype=bool)}
        for name in _PER_AGENT:
            old = getattr(self, name)
            setattr(self, name, np.concatenate([old, new[name].astype(old.dtype)]))
        self._next_id += k
        return np.arange(p, p + k)

    def _remove_at_sinks(self) -> None:
        """Remove (valid False) every walking agent whose current waypoint is a sink and that is inside its radius
        (pedsim_simulator's Scene::moveAllAgents, after the move); compact the arrays when removed rows pile up."""
        target = self._target_index()
        heading = np.flatnonzero(self.valid & (self.status == _WALKING) & (self.shop < 0)
                                 & self.waypoint_sink[target])
        d = np.linalg.norm(self.positions[heading] - self.waypoint_pos[target[heading]], axis=1)
        gone = heading[d < self.waypoint_r[target[heading]]]
        if len(gone) == 0:
            return
        self.valid[gone] = False
        self.velocities[gone] = 0.0
        self.status[gone] = _IDLE
        self.removed += len(gone)
        dead = int(np.count_nonzero(~self.valid))
        if dead > max(COMPACT_MIN, len(self.valid) - dead):
            self._compact()

    def _compact(self) -> None:
        """Drop the rows of agents out of the simulation; queue lines follow, group ids are renumbered."""
        keep = self.valid.copy()
        row = np.cumsum(keep) - 1  # (P,) new row of each kept agent
        for name in _PER_AGENT:
            setattr(self, name, getattr(self, name)[keep])
        self.queue_lines = [[int(row[p]) for p in line] for line in self.queue_lines]  # lines hold live agents
        self.groups = np.unique(self.groups, return_inverse=True)[1].reshape(-1).astype(np.int64)
        self._next_group = int(self.groups.max()) + 1 if len(self.groups) else 0

    # ------------------------------------------------------------------------------------- shopping
    def _update_shopping(self, dt: float) -> None:
        """pedsim_simulator's AgentStateMachine for attractions, all agents at once from the state at the step's
        start. An agent that neither shops nor queues (walking to a queue or in one) starts shopping when a member
        of its group shops (at that member's attraction), else with probability
        shop_probability x strength x (1 - d / shop_range) x dt at the closest attraction (centre distance d <
        shop_range). A shopping agent stops when a group member stopped at the step before, else with probability
        shop_leave_probability x dt; its group's other shoppers stop at the next step. A new shopper walks to a
        uniform point of the area; after shop_dwell s within shop_reach_distance of it, to a point a
        N(0, shop_offset_std) distance away in one of the 8 compass directions (kept when shorter than sqrt(2) m),
        clamped to the area. (pedsim_ros's angle draw returns the index 0-8 of its list of angles as degrees:
        here the angle it lists.)"""
        cfg = self.config
        shopping = self.valid & (self.shop >= 0)  # (P,)
        free = self.valid & (self.shop < 0) & (self.status != _TO_QUEUE) & (self.status != _IN_QUEUE)
        # the attraction a group shops at: its lowest-index shopper's that has not been told to stop
        leaders = np.flatnonzero(shopping & ~self.shop_lose)[::-1]  # descending, so the lowest index is written last
        group_shop = np.full(max(len(self.groups), int(self.groups.max(initial=-1)) + 1), -1, dtype=np.int64)
        group_shop[self.groups[leaders]] = self.shop[leaders]
        inherit = free & (group_shop[self.groups] >= 0)
        chance = np.flatnonzero(free & ~inherit)
        d, nearest = self._attraction_tree.query(self.positions[chance])  # (K,), (K,) closest centre
        p = cfg.shop_probability * self.attraction_strength[nearest] * np.maximum(1 - d / cfg.shop_range, 0.0) * dt
        start_by_chance = self.rng.random(len(chance)) < np.clip(p, 0.0, 1.0)
        stopping = np.flatnonzero(shopping)
        stop = stopping[self.shop_lose[stopping] | (self.rng.random(len(stopping)) < cfg.shop_leave_probability * dt)]
        # stops first: the group's other shoppers are told
        if len(stop):
            told = np.isin(self.groups, self.groups[stop]) & shopping
            self.shop_lose[told] = True
            self.shop[stop], self.shop_lose[stop], self.shop_since[stop] = -1, False, np.nan
        starters = np.concatenate([chance[start_by_chance], np.flatnonzero(inherit)])
        at = np.concatenate([nearest[start_by_chance], group_shop[self.groups[inherit]]])
        if len(starters):
            order = np.argsort(starters, kind="stable")
            starters, at = starters[order], at[order]
            self.shop[starters], self.shop_lose[starters], self.shop_since[starters] = at, False, np.nan
            self.shop_target[starters] = self.attraction_pos[at] + self.rng.uniform(-1, 1, (len(at), 2)) * \
                self.attraction_half[at]
        # shoppers who stood at their point for shop_dwell s move on
        shoppers = np.flatnonzero(self.valid & (self.shop >= 0))
        near = np.linalg.norm(self.positions[shoppers] - self.shop_target[shoppers], axis=1) <= cfg.shop_reach_distance
        arrived = shoppers[near & np.isnan(self.shop_since[shoppers])]
        self.shop_since[arrived] = self.time
        done = shoppers[near & (self.time - self.shop_since[shoppers] >= cfg.shop_dwell)]
        if len(done):
            radius = self.rng.normal(0.0, cfg.shop_offset_std, len(done))  # (D,)
            angle = np.deg2rad(45.0 * self.rng.integers(0, 8, len(done)))
            offset = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)  # (D, 2)
            offset[np.sum(offset * offset, axis=1) < 2.0] = 0.0
            a = self.shop[done]
            lo, hi = self.attraction_pos[a] - self.attraction_half[a], self.attraction_pos[a] + self.attraction_half[a]
            self.shop_target[done] = np.clip(self.shop_target[done] + offset, lo, hi)
            self.shop_since[done] = np.nan

    # -------------------------------------------------------------------------------------- routing
    def _enter_leg(self, agents: np.ndarray) -> None:
        """Set the status of `agents` (indices) from their current route entry."""
        rl = self.route_len[self.cluster[agents]]
        kind = self.route_kind[self.cluster[agents], np.minimum(self.leg[agents], self.route_kind.shape[1] - 1)]
        status = np.where(rl == 0, _IDLE, np.where(kind == 0, _WALKING, _TO_QUEUE))
        self.status[agents] = np.where(self.valid[agents], status, _IDLE)

    def _advance(self, agents: np.ndarray) -> None:
        self.completed[agents] += 1
        self.leg[agents] = (self.leg[agents] + 1) % np.maximum(self.route_len[self.cluster[agents]], 1)
        self._enter_leg(agents)

    def _target_index(self) -> np.ndarray:
        """(P,) index of the current waypoint or queue of every agent."""
        return self.route_target[self.cluster, np.minimum(self.leg, self.route_target.shape[1] - 1)]

    def _update_routes(self) -> np.ndarray:
        """Move agents on along their routes; return each agent's route target point (P, 2) (NaN: none)."""
        cfg = self.config
        target_idx = self._target_index()
        walking = np.flatnonzero((self.status == _WALKING) & (self.shop < 0))  # shoppers keep their route entry
        reached = np.linalg.norm(self.positions[walking] - self.waypoint_pos[target_idx[walking]], axis=1)
        # an agent heading for a sink does not move on: it is removed after the move (`_remove_at_sinks`)
        self._advance(walking[(reached < self.waypoint_r[target_idx[walking]])
                              & ~self.waypoint_sink[target_idx[walking]]])
        for q, line in enumerate(self.queue_lines):
            if line and np.isinf(self.service_end[q]):
                if np.linalg.norm(self.positions[line[0]] - self.queue_pos[q]) < cfg.queue_head_radius:
                    self.service_end[q] = self.time + self.rng.gamma(cfg.service_shape, cfg.service_scale)
            if line and self.time >= self.service_end[q]:
                self.service_end[q] = np.inf
                self._advance(np.array([line.pop(0)]))
        target_idx = self._target_index()
        targets = np.full((len(self.cluster), 2), np.nan)
        walking = self.status == _WALKING
        targets[walking] = self.waypoint_pos[target_idx[walking]]
        for p in np.flatnonzero(self.status == _TO_QUEUE):
            q = target_idx[p]
            end = self.queue_pos[q] + len(self.queue_lines[q]) * cfg.queue_spacing * self.queue_back[q]
            if np.linalg.norm(self.positions[p] - end) < cfg.queue_join_radius:
                self.queue_lines[q].append(int(p))
                self.status[p] = _IN_QUEUE
            targets[p] = end
        for q, line in enumerate(self.queue_lines):
            for slot, p in enumerate(line):
                targets[p] = self.queue_pos[q] + slot * cfg.queue_spacing * self.queue_back[q]
        return targets

    # ----------------------------------------------------------------------------------------- forces
    def _group_forces(self, direction: np.ndarray, pairs_i: np.ndarray, pairs_j: np.ndarray) -> np.ndarray:
        """Gaze + coherence + repulsion (P, 2); direction (P, 2) unit desired directions (0 when none);
        pairs: directed neighbour pairs within at least the group overlap distance."""
        cfg = self.config
        n = len(self.positions)
        act = self.valid.astype(float)
        size = np.bincount(self.groups, act, minlength=n).astype(np.float64)  # (G,) group ids are < P
        com = _sum_by(self.groups, act[:, None] * self.positions, n) / np.maximum(size, 1)[:, None]  # (G, 2)
        m = size[self.groups]  # (P,) own group size
        grouped = self.valid & (m > 1)
        force = np.zeros((n, 2))
        # gaze: with the others' centre behind (outside the 90 deg vision field), slow down by the projection
        # of the way to it on the walking direction (pedsim_simulator's default, smoother than the paper's)
        others = (m[:, None] * com[self.groups] - self.positions) / np.maximum(m - 1, 1)[:, None]
        rel = others - self.positions
        along = np.sum(direction * rel, 1)  # direction is unit or zero
        gaze = grouped & (along < 0)
        force[gaze] += cfg.group_gaze_weight * along[gaze, None] * direction[gaze]
        # coherence: walk toward the group's centre, softly switched on beyond (size - 1) / 2 (pedsim's default)
        rel = com[self.groups] - self.positions
        dist = np.linalg.norm(rel, axis=1)
        soft = cfg.group_coherence_weight * (np.tanh(dist - (m - 1) / 2) + 1) / 2
        force[grouped] += soft[grouped, None] * rel[grouped]
        # repulsion: members overlapping each other push apart
        same = self.groups[pairs_i] == self.groups[pairs_j]
        diff = self.positions[pairs_i[same]] - self.positions[pairs_j[same]]
        close = np.linalg.norm(diff, axis=1) < cfg.group_overlap_distance
        force += cfg.group_repulsion_weight * _sum_by(pairs_i[same][close], diff[close], n)
        return force

    def _along_wall(self, direction: np.ndarray, nearest: tuple) -> np.ndarray:
        """Force (P, 2) along the nearest wall for agents stuck facing it; nearest: `nearest_walls`."""
        cfg = self.config
        force = np.zeros_like(self.positions)
        k, closest, dist = nearest
        to_wall = closest - self.positions
        cos = np.sum(direction * to_wall, 1) / np.maximum(dist, 1e-12)  # direction is unit or zero
        stuck = (
            (np.linalg.norm(self.velocities, axis=1) <= cfg.along_wall_speed)
            & (dist <= cfg.along_wall_distance)
            & (cos >= np.cos(np.deg2rad(cfg.along_wall_angle)))
        )
        seg = self.walls[k, 2:] - self.walls[k, :2]
        seg /= np.maximum(np.linalg.norm(seg, axis=1), 1e-12)[:, None]
        sign = np.where(np.sum(direction * seg, 1) >= 0, 1.0, -1.0)
        force[stuck] = cfg.along_wall_weight * sign[stuck, None] * seg[stuck]
        return force

    # ------------------------------------------------------------------------------------------- step
    def step(self, dt: float, robot_position=None, robot_velocity=None, robot_radius: float = RobotSpec().radius) -> None:
        """Advance the crowd by dt seconds; the robot (world frame position (2,), velocity (2,), body radius)
        repels. In order: sources whose spawn is due add pedestrians, shopping starts and stops, routes move on,
        forces and the move, then sinks remove the agents inside them."""
        if not (np.isfinite(dt) and dt > 0):
            raise CrowdFMError(f"Crowd.step dt must be a positive finite number, got {dt!r}")
        for name, value in (("robot_position", robot_position), ("robot_velocity", robot_velocity)):
            if value is not None and not np.all(np.isfinite(np.asarray(value, dtype=float))):
                raise CrowdFMError(f"Crowd.step {name} must be finite, got {value!r}")
        cfg = self.config
        while self._sources and self.time >= self._next_spawn - SPAWN_EPS:
            self._spawn_sources(robot_position)
            self._next_spawn += self.scenario.spawn_period
        if len(self.attraction_pos):
            self._update_shopping(dt)
        targets = self._update_routes()
        shopping = self.shop >= 0  # (P,) only valid agents shop
        targets[shopping] = self.shop_target[shopping]
        to_target = targets - self.positions
        dist = np.linalg.norm(to_target, axis=1)
        has = np.isfinite(dist) & (dist > 1e-9) & ~(shopping & (dist < cfg.shop_point_radius))
        direction = np.zeros_like(self.positions)
        direction[has] = to_target[has] / dist[has, None]
        speed = self.desired_speeds.copy()
        # in a queue, slow down into the slot instead of overshooting it
        queued = self.status == _IN_QUEUE
        speed[queued] = np.minimum(speed[queued], dist[queued] / cfg.tau)
        desired = (speed[:, None] * direction - self.velocities) / cfg.tau

        active = self.valid
        pairs = neighbour_pairs(self.positions, cfg.neighbour_range, active)
        close = neighbour_pairs(self.positions, max(2 * cfg.body_radius, cfg.group_overlap_distance), active)
        social = social_forces(self.positions, self.velocities, cfg, active, robot_position, robot_velocity, pairs)
        contact = contact_forces(self.positions, self.radii, close, cfg.contact_weight)
        group = self._group_forces(direction, *close)
        noise = self.rng.normal(0.0, cfg.random_weight, self.positions.shape)
        # shoppers feel no social (robot included), group or random force (pedsim's ShoppingPlanner::setAgent)
        social[shopping] = group[shopping] = noise[shopping] = 0.0
        accel = desired + social + contact + group + noise
        if len(self.walls):
            nearest = nearest_walls(self.positions, self.walls)
            accel += obstacle_forces(self.positions, nearest, cfg) + self._along_wall(direction, nearest)
        if cfg.robot_interaction == "body" and robot_position is not None:
            accel += robot_body_forces(self.positions, robot_position, cfg, active, robot_radius)
        velocities = self.velocities + dt * accel
        cap = cfg.max_speed_factor * self.desired_speeds
        speed_now = np.linalg.norm(velocities, axis=1)
        over = speed_now > cap
        velocities[over] *= (cap[over] / np.maximum(speed_now[over], 1e-12))[:, None]
        velocities[~active] = 0.0
        new_positions = self.positions + dt * velocities
        if len(self.walls):
            # only a step longer than the distance to the nearest wall can cross one
            near = np.flatnonzero(np.linalg.norm(new_positions - self.positions, axis=1) >= nearest[2])
            blocked = near[segments_cross(self.positions[near], new_positions[near], self.walls)]
            new_positions[blocked] = self.positions[blocked]
            velocities[blocked] = self._slide(self.positions[blocked], velocities[blocked])
        self.positions, self.velocities = new_positions, velocities
        self.time += dt
        if self.waypoint_sink.any():
            self._remove_at_sinks()

    def _slide(self, positions: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """Velocities (B, 2) with the component into the nearest wall removed."""
        _, closest, dist = nearest_walls(positions, self.walls)
        normal = (positions - closest) / np.maximum(dist, 1e-12)[:, None]  # away from the wall
        into = np.minimum(np.sum(velocities * normal, 1), 0.0)
        return velocities - into[:, None] * normal

"""Planner "cohan": CoHAN 2.0 (Singamaneni et al.; LAAS-HRI/CoHAN2.0, `hateb_local_planner`), a human-aware
time-elastic band, with the weights and limits of the PEDSIM configuration the lab ran
(`cohan_stage_navigation/config/robot/hateb_local_planner_params.yaml`). Our own numpy/scipy code.

The optimisation (`teb_edges.py` for the edges):
- variables: the robot's band, poses (x, y, theta) and the time steps dT between them, start (the robot, ego
  origin) and goal (the subgoal) fixed; in dual-band mode one band more for each of the 2 nearest moving
  humans (start: where they are, goal: the prediction's end), all optimised jointly;
- edges, robot: velocity, acceleration (the first one from the measured velocity; free goal velocity),
  time-optimal, shortest path, via-points every 0.2 m, non-holonomic kinematics and forward drive, obstacles
  (the k nearest LiDAR points per pose, min distance 0.2 m beyond the 0.34 m footprint), dynamic obstacles (the
  tracked humans not co-planned, predicted at constant velocity at the pose's time); humans: velocity,
  nominal velocity (their measured speed), acceleration, time-optimal, via-points along their prediction,
  kinematics, obstacles; human-aware:
  robot-human safety (0.6 m, quadratic, only while the nearest co-planned human is within 2 m), human-human
  safety (0.4 m), relative velocity (above 1.5) and visibility (above 2.5);
- solved as sparse nonlinear least squares, residual sqrt(w) e per edge component (so sum r^2 is TEB's cost),
  with analytic Jacobians, the time steps bounded below: 4 outer iterations, each resizing the bands (TEB's
  autoResize, dt_ref 0.125 s, hysteresis 0.0125 s) and rebuilding the edges (obstacle association through a
  KD-tree of the scan built once a cycle, dynamic-obstacle times), then 8 iterations of g2o's
  Levenberg-Marquardt (`teb_edges.levenberg_marquardt`: the normal equations are banded once the bands'
  variables interleave by index, and solved by a banded Cholesky) or 8 evaluations of
  `scipy.optimize.least_squares(method="trf")` (config `solver`).
- re-initialised every cycle (their `disable_warm_start: True`) along the global plan (config `initial_path`,
  default "global"): move_base's global planner runs on their global costmap (static map, inflation 0.4 m,
  the agent layers); our observation has neither map nor path, so `CoHANPlanner.global_plan` plans, each cycle,
  from the robot to the subgoal on a small grid costmap of the LiDAR points less the tracked humans' returns,
  with the non-moving visible humans marked as the StaticAgentLayer marks a stopped one (a moving human is in
  neither agent layer, so a head-on walker leaves the plan straight). The band is TEB's
  initTrajectoryToGoal(plan) with hateb's teb_init_skip_dist 0.4 m (a pose every 0.4 m along the plan, split
  by the first resize), the via-points are the plan's points every 0.2 m (updateViaPointsContainer), the
  humans' bands the same along their straight predictions. `initial_path="straight"` keeps the version before:
  the straight line to the subgoal, poses every dt_ref * max_vel_x; from it a head-on walker who never yields
  came to 0.56 m (each cycle under-converged after 4 x 8 iterations), from the plan's coarser poses to 0.82 m.

Differences from hateb's own code, found and measured but not changed (issue 19): hateb's `autoResize` is the
one-pass TEB version (halve every step above dt_ref + hyst, merge below dt_ref - hyst), ours the newer TEB's loop
with the carry-over branch (in closed loop a head-on walker came to 0.434 m with theirs and g2o's step cap, 0.569 m with ours); its
human bands use the robot's acceleration edges (`cfg_->robot.acc_lim_x/theta`, so `agent_acc_lim_*` is never
read); the humans' start velocity is the tracked twist in the odometry frame read as a forward speed; the lab's
`max_vel_y: 0.7` and `max_agent_vel_y: 0.4` select hateb's holonomic edges with `weight_kinematics_nh: 1.0`; the
human via-point index is clamped with the robot band's size.

The command is TEB's: (v, omega) of the optimised band's first segment, within the config's velocity limits
and the acceleration reachable in one control period from the current velocity (the observation's) and turn
rate (the last command), then within the robot's own limits (`RobotSpec`). The band, interpolated at the
plan's times and held at its end, is the plan's trajectory; `Plan.safe` comes from the shared
`velocity_plan`.

Modes (`ModeMachine`, CoHAN's behaviour tree `all_modes.xml` reduced to its conditions):
- single band: no moving (speed > 0.1 m/s) human in the front half-plane within 10 m; the tracked humans are
  dynamic obstacles (constant velocity), their LiDAR returns stay as static obstacles (a costmap would hold them);
- dual band: otherwise; the 2 nearest moving visible humans get bands predicted to a point 0.5 m behind the
  robot (straight, not along a global-planner path), the others are dynamic obstacles;
- velocity obstacle: the robot made < 0.12 m progress (dead reckoning) in the last 2 s with a human within
  2.5 m; humans are dynamic obstacles at constant velocity and their LiDAR returns are dropped;
- backoff: 20 cycles in a row stuck that way; the robot reverses up to 0.5 m (at most 3 s; standing still if
  `RobotSpec.v_reverse` is 0, as our default robot cannot reverse), then plans again.

Left out: the local costmap's layers and costmap_converter (LiDAR points are the band's point obstacles; the
global plan's grid stands in for the global costmap), a STATIC human's Gaussian costs in that grid (a human
still since first seen: without track ids every still human is marked as a STOPPED one), the inflation edge,
invisible humans at map occlusions (needs the map), the passthrough mode at doors and pillars (map-specific),
the Bayesian/map-specific goal prediction (`goals_adream.yaml` is the LAAS map), static-human visibility, the
human bands' dynamic-obstacle edges, homotopy-class planning (not enabled in their configuration) and TEB's
feasibility check. Humans: only the 5 nearest tracks are used (the lab's PEDSIM bridge publishes
`num_closest_agents=5`), ground truth or not as our tracker gives them.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, fields, replace
from enum import Enum
from functools import cached_property

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from crowdfm.errors import ConfigError, ScenarioError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, register_planner
from crowdfm.planning.baselines import teb_edges as te
from crowdfm.planning.baselines.common import velocity_plan
from crowdfm.robot import RobotSpec
from crowdfm.sim.global_path import GlobalPlanner, GlobalPlannerConfig, OccupancyGrid
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

INITIAL_PATHS = ("global", "straight")
PARAMS = "hateb_local_planner_params.yaml (cohan_stage_navigation, loaded by pedsim_cohan's cohan_move_base.launch)"


@dataclass(frozen=True)
class CoHANConfig:
    """CoHAN 2.0 as run in PEDSIM. Sources: the lab's PEDSIM parameters (`PARAMS`), the hateb code defaults,
    or ours where marked."""

    robot: RobotSpec = field(default_factory=RobotSpec)
    """the robot's own limits; they bound the commands after the config's"""
    control_dt: float = 0.1
    """control period, s (controller_frequency 10 Hz, move_base_params.yaml)"""
    # robot limits
    max_vel_x: float = 0.7
    """m/s (PARAMS max_vel_x)"""
    max_vel_x_backwards: float = 0.4
    """m/s (PARAMS max_vel_x_backwards)"""
    max_vel_theta: float = 1.2
    """rad/s (PARAMS max_vel_theta)"""
    acc_lim_x: float = 0.3
    """m/s^2 (PARAMS acc_lim_x)"""
    acc_lim_theta: float = 0.4
    """rad/s^2 (PARAMS acc_lim_theta)"""
    footprint_radius: float = 0.34
    """m, circular footprint (PARAMS footprint_model.radius)"""
    min_obstacle_dist: float = 0.2
    """m beyond the footprint (PARAMS min_obstacle_dist)"""
    # humans
    agent_radius: float = 0.3
    """m (PARAMS agent_radius)"""
    max_agent_vel_x: float = 1.3
    """m/s (PARAMS max_agent_vel_x)"""
    max_agent_vel_x_backwards: float = 0.01
    """m/s (PARAMS max_agent_vel_x_backwards)"""
    max_agent_vel_theta: float = 1.1
    """rad/s (PARAMS max_agent_vel_theta)"""
    agent_acc_lim_x: float = 0.6
    """m/s^2 (PARAMS agent_acc_lim_x)"""
    agent_acc_lim_theta: float = 0.8
    """rad/s^2 (PARAMS agent_acc_lim_theta)"""
    min_agent_robot_dist: float = 0.6
    """m between the bodies (PARAMS min_agent_robot_dist)"""
    min_agent_agent_dist: float = 0.4
    """m between the bodies (PARAMS min_agent_agent_dist)"""
    agent_robot_safety_range: float = 2.0
    """m, centre distance: the robot-human safety edges exist only while the nearest co-planned human is nearer
    (hateb optimal_planner.cpp, AddEdgesAgentRobotSafety)"""
    rel_vel_cost_threshold: float = 1.5
    """(PARAMS rel_vel_cost_threshold)"""
    visibility_cost_threshold: float = 2.5
    """(PARAMS visibility_cost_threshold)"""
    fov: float = 90.0
    """degrees: the robot is outside a human's view beyond this angle from their heading (the issue: 90)"""
    num_agents: int = 2
    """humans co-planned with a band (hateb_local_planner_ros.cpp, hard-coded 2)"""
    num_humans: int = 5
    """nearest tracks used at all (pedsim_cohan.launch num_closest_agents=5)"""
    # optimisation
    dt_ref: float = 0.125
    """s (PARAMS dt_ref)"""
    dt_hysteresis: float = 0.0125
    """s (PARAMS dt_hysteresis)"""
    min_samples: int = 3
    """fewest poses of a band (TEB default min_samples)"""
    max_samples: int = 100
    """most poses of a band (ours; TEB's 500 is never reached over a 3 m band)"""
    outer_iterations: int = 4
    """(PARAMS no_outer_iterations)"""
    inner_iterations: int = 8
    """solver iterations per outer iteration (PARAMS no_inner_iterations: g2o LM iterations; for "trf",
    least_squares' max_nfev)"""
    penalty_epsilon: float = 0.01
    """(PARAMS penalty_epsilon)"""
    viapoint_separation: float = 0.2
    """m (PARAMS global_plan_viapoint_sep)"""
    initial_path: str = "global"
    """what the bands are initialised along, every cycle (PARAMS disable_warm_start: True): "global" (CoHAN's):
    the robot's band along a path planned each cycle on a local grid costmap (`global_plan`: move_base's
    global planner on their global costmap), poses every `teb_init_skip_dist` as TEB's
    initTrajectoryToGoal(plan), via-points on the path; the humans' bands the same way along their straight
    predictions; "straight" (before this option): the straight line to the subgoal, poses every
    dt_ref * max_vel_x, via-points on the line"""
    teb_init_skip_dist: float = 0.4
    """m between the poses of a band initialised along a path (hateb's teb_init_skip_dist default; not in
    PARAMS)"""
    costmap_resolution: float = 0.1
    """m, cell of the local grid costmap the path is planned on (ours; their global costmap takes the map's
    resolution)"""
    costmap_margin: float = 2.0
    """m the grid costmap extends beyond the robot and the subgoal (ours; their global costmap is the whole map)"""
    inscribed_radius: float = 0.335
    """m: grid cells nearer a LiDAR point are lethal for the path (the inscribed radius 0.325 of the global
    costmap's footprint polygon + footprint_padding 0.01, global_costmap_params.yaml)"""
    inflation_radius: float = 0.4
    """m: cells nearer a LiDAR point than this (and beyond `inscribed_radius`) are inflated
    (global_costmap_params.yaml inflater.inflation_radius)"""
    inflated_cost: float = 4.04
    """extra cost of moving through an inflated cell, per metre (1 = double): global_planner's defaults
    (neutral_cost 50, cost_factor 3, lethal_cost 253) price a cell 50 + 3 cost, capped at 252, and the
    inflation's cost within 0.4 m is >= 131, so an inflated cell costs 252 / 50 = 5.04 times a free one"""
    stopped_agent_radius: float = 0.31
    """m: a non-moving visible human is a lethal disk of this radius in the path's costmap (StaticAgentLayer's
    STOPPED state, global_costmap_params.yaml human_layer_static.agent_radius); moving humans are not marked"""
    obstacles_per_pose: int = 3
    """nearest LiDAR points per pose that get an obstacle edge (ours: TEB associates costmap obstacles)"""
    solver: str = "lm"
    """"lm": g2o's Levenberg-Marquardt (what TEB runs; banded normal equations, `teb_edges.levenberg_marquardt`),
    "trf": scipy.optimize.least_squares(method="trf") on the same residuals and sparse Jacobians (slower: its
    LSMR subproblem solves dominate)"""
    backend: str = "numba"
    """how the edges and normal equations are computed: "numba" (compiled loops, `teb_kernels`) or "numpy" (the
    edge functions of `teb_edges`, the reference: the same bands to rounding, several times slower)"""
    min_dt: float = 0.01
    """s, lower bound of every time step in the solver (ours: g2o leaves dT free and its edges keep it positive)"""
    # weights (PARAMS unless said)
    weight_max_vel_x: float = 2.0
    weight_max_vel_theta: float = 1.0
    weight_acc_lim_x: float = 1.0
    weight_acc_lim_theta: float = 1.0
    weight_kinematics_nh: float = 1000.0
    """(TEB's code default and _nh.yaml; PARAMS has 1.0, which lets a unicycle's band slide sideways)"""
    weight_kinematics_forward_drive: float = 1.0
    weight_optimaltime: float = 1.0
    weight_shortest_path: float = 1.0
    weight_obstacle: float = 50.0
    weight_dynamic_obstacle: float = 50.0
    weight_viapoint: float = 0.05
    weight_max_agent_vel_x: float = 4.0
    weight_max_agent_vel_theta: float = 2.0
    weight_nominal_agent_vel_x: float = 2.0
    """(PARAMS; the human bands' speed near their measured speed, hateb's use_agent_elastic_vel default True)"""
    weight_agent_acc_lim_x: float = 2.0
    weight_agent_acc_lim_theta: float = 2.0
    weight_agent_optimaltime: float = 3.0
    weight_agent_viapoint: float = 0.5
    weight_agent_robot_safety: float = 5.0
    weight_agent_agent_safety: float = 2.0
    """(PARAMS; hateb fills this information matrix but never sets it on the edge)"""
    weight_agent_robot_rel_vel: float = 5.0
    weight_agent_robot_visibility: float = 5.0
    # modes
    local_range: float = 7.5
    """m: a subgoal farther than this is pulled in along its direction (TEB plans inside the local costmap,
    15 x 15 m in their local_costmap_params.yaml)"""
    xy_goal_tolerance: float = 0.2
    """m: a subgoal this near stops the robot (PARAMS xy_goal_tolerance)"""
    moving_speed: float = 0.1
    """m/s above which a human counts as moving (ours)"""
    dual_band_range: float = 10.0
    """m: a moving visible human this near switches to dual band (CoHAN's behaviour tree)"""
    behind_distance: float = 0.5
    """m behind the robot where dual band predicts a human to go (CoHAN's 'behind' prediction)"""
    stuck_time: float = 2.0
    """s over which progress is measured (CoHAN's behaviour tree)"""
    stuck_progress: float = 0.12
    """m: less progress than this in stuck_time is no progress (CoHAN's behaviour tree)"""
    stuck_human_range: float = 2.5
    """m: velocity-obstacle mode only with a human this near (CoHAN's behaviour tree)"""
    blocked_cycles: int = 20
    """cycles stuck in a row that trigger backoff (CoHAN's behaviour tree: 20 ticks)"""
    backoff_distance: float = 0.5
    """m reversed in backoff (research note's simplification of CoHAN's backoff)"""
    backoff_time: float = 3.0
    """s at most in backoff (ours)"""
    backoff_speed: float = 0.2
    """m/s reversing in backoff (ours)"""

    def __post_init__(self):
        if not isinstance(self.robot, RobotSpec):
            raise ConfigError(f"CoHANConfig.robot must be a RobotSpec, got {self.robot!r}")
        ints = {"num_agents": 0, "num_humans": 0, "min_samples": 3, "max_samples": 3, "outer_iterations": 1,
                "inner_iterations": 1, "obstacles_per_pose": 0, "blocked_cycles": 1}
        nonneg = {"max_vel_x_backwards", "max_agent_vel_x_backwards", "min_obstacle_dist", "min_agent_robot_dist",
                  "min_agent_agent_dist", "penalty_epsilon", "behind_distance", "moving_speed", "xy_goal_tolerance",
                  "backoff_distance", "backoff_speed", "teb_init_skip_dist", "costmap_margin", "inflated_cost",
                  "stopped_agent_radius"}
        for f in fields(self):
            name, value = f.name, getattr(self, f.name)
            if name == "robot":
                continue
            if name == "solver":
                if value not in ("lm", "trf"):
                    raise ConfigError(f"CoHANConfig.solver must be 'lm' or 'trf', got {value!r}")
                continue
            if name == "initial_path":
                if value not in INITIAL_PATHS:
                    raise ConfigError(f"CoHANConfig.initial_path must be one of {INITIAL_PATHS}, got {value!r}")
                continue
            if name == "backend":
                if value not in te.BACKENDS:
                    raise ConfigError(f"CoHANConfig.backend must be one of {te.BACKENDS}, got {value!r}")
                continue
            if name in ints:
                if isinstance(value, bool) or not isinstance(value, int) or value < ints[name]:
                    raise ConfigError(f"CoHANConfig.{name} must be an integer >= {ints[name]}, got {value!r}")
                continue
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if not ok or value < 0 or (value == 0 and name not in nonneg and not name.startswith("weight_")):
                kind = "non-negative" if name in nonneg or name.startswith("weight_") else "positive"
                raise ConfigError(f"CoHANConfig.{name} must be a {kind} finite number, got {value!r}")
        if self.max_samples < self.min_samples:
            raise ConfigError(f"CoHANConfig.max_samples must be >= min_samples={self.min_samples}, got {self.max_samples!r}")
        if self.dt_hysteresis >= self.dt_ref:
            raise ConfigError(f"CoHANConfig.dt_hysteresis must be below dt_ref={self.dt_ref}, got {self.dt_hysteresis!r}")
        if self.min_dt >= self.dt_ref - self.dt_hysteresis:
            raise ConfigError(f"CoHANConfig.min_dt must be below dt_ref - dt_hysteresis, got {self.min_dt!r}")
        if not self.inflation_radius > self.inscribed_radius:
            raise ConfigError(f"CoHANConfig.inflation_radius must exceed inscribed_radius={self.inscribed_radius}, "
                              f"got {self.inflation_radius!r}")
        if not self.fov < 180.0:
            raise ConfigError(f"CoHANConfig.fov must be below 180 degrees, got {self.fov!r}")
        if self.num_agents > self.num_humans:
            raise ConfigError(f"CoHANConfig.num_agents must not exceed num_humans={self.num_humans}, got {self.num_agents!r}")


# --- bands ------------------------------------------------------------------------------------------------------


@dataclass
class Band:
    """A time-elastic band: poses (N, 3) (x, y, theta) and time steps dts (N-1,) between them."""

    poses: np.ndarray
    dts: np.ndarray

    @property
    def times(self) -> np.ndarray:
        """(N,) time of each pose from the start."""
        return np.concatenate([[0.0], np.cumsum(self.dts)])


def straight_band(start: np.ndarray, goal: np.ndarray, spacing: float, v_max: float, w_max: float,
                  min_samples: int = 3, max_samples: int = 100) -> Band:
    """TEB's initTrajectoryToGoal on a straight path: poses every ~`spacing` m from start (x, y, theta) to goal
    (x, y, theta), intermediate headings along the line, each time step what the speed / turn limit needs."""
    start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    length = float(np.hypot(*(goal[:2] - start[:2])))
    n = min(max(min_samples, int(math.ceil(length / spacing)) + 1), max_samples)
    s = np.linspace(0.0, 1.0, n)
    poses = np.empty((n, 3))
    poses[:, :2] = start[:2] + s[:, None] * (goal[:2] - start[:2])
    poses[:, 2] = math.atan2(goal[1] - start[1], goal[0] - start[0]) if length > 1e-9 else goal[2]
    poses[0, 2], poses[-1, 2] = start[2], goal[2]
    seg = np.hypot(*np.diff(poses[:, :2], axis=0).T)  # (N-1,)
    turn = np.abs(te.wrap(np.diff(poses[:, 2])))
    dts = np.maximum(np.maximum(seg / v_max, turn / w_max), 1e-3)
    return Band(poses, dts)


def _delta_t(a: np.ndarray, b: np.ndarray, v_max: float, w_max: float) -> float:
    """TEB's estimateDeltaT: the time from pose a to pose b (x, y, theta) at the speed and turn-rate limits."""
    return max(math.hypot(b[0] - a[0], b[1] - a[1]) / v_max, abs(float(te.wrap(b[2] - a[2]))) / w_max)


def band_from_path(path: np.ndarray, start_theta: float, goal_theta: float, v_max: float, w_max: float,
                   min_samples: int = 3, skip: float = 0.4) -> Band:
    """TEB's initTrajectoryToGoal(plan) (hateb's, with teb_init_skip_dist): the start pose (path[0],
    start_theta); then each inner point of `path` (L, 2) at least `skip` m from the last one taken, heading along
    the path's next segment; poses midway to the goal while fewer than min_samples - 1; the goal (path[-1],
    goal_theta). Each time step is `_delta_t` from the pose before (at least 1 ms)."""
    path = np.asarray(path, np.float64)
    poses = [np.array([path[0, 0], path[0, 1], start_theta])]
    last = path[0]
    for i in range(1, len(path) - 1):
        if skip > 0 and math.hypot(*(path[i] - last)) < skip:
            continue
        last = path[i]
        d = path[i + 1] - path[i]
        poses.append(np.array([path[i, 0], path[i, 1], math.atan2(d[1], d[0])]))
    goal = np.array([path[-1, 0], path[-1, 1], goal_theta])
    while len(poses) < min_samples - 1:  # PoseSE2::average of the last pose and the goal
        a = poses[-1]
        poses.append(np.array([(a[0] + goal[0]) / 2, (a[1] + goal[1]) / 2,
                               math.atan2(math.sin(a[2]) + math.sin(goal[2]), math.cos(a[2]) + math.cos(goal[2]))]))
    poses.append(goal)
    dts = [max(_delta_t(a, b, v_max, w_max), 1e-3) for a, b in zip(poses[:-1], poses[1:])]
    return Band(np.array(poses), np.array(dts))


def via_points_along(path: np.ndarray, separation: float) -> np.ndarray:
    """TEB's updateViaPointsContainer: the points of `path` (L, 2) after the first, each taken when at least
    `separation` m from the last one taken (the first: path[0]). Returns (V, 2)."""
    path = np.asarray(path, np.float64)
    out, last = [], path[0]
    for p in path[1:]:
        if math.hypot(*(p - last)) >= separation:
            out.append(p)
            last = p
    return np.array(out).reshape(-1, 2)


def straight_via_points(start: np.ndarray, goal: np.ndarray, separation: float) -> np.ndarray:
    """Via-points every `separation` m along the straight line from start (2,) to goal (2,), the goal excluded
    unless a whole multiple away: (V, 2) (initial_path "straight")."""
    start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    length = float(np.hypot(*(goal - start)))
    k = int(length // separation)
    if k < 1:
        return np.zeros((0, 2))
    return start + np.outer(np.arange(1, k + 1) * separation / length, goal - start)


def polyline(start: np.ndarray, goal: np.ndarray, spacing: float) -> np.ndarray:
    """The straight segment from start (2,) to goal (2,) as points about `spacing` apart, both ends included: (L, 2)."""
    start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)
    n = max(int(math.ceil(math.hypot(*(goal - start)) / spacing)), 1)
    return start + np.linspace(0.0, 1.0, n + 1)[:, None] * (goal - start)


def _segment_clear(a: np.ndarray, b: np.ndarray, points: np.ndarray, radius: float) -> bool:
    """Whether every point (P, 2) is farther than `radius` from the segment a-b (2,)."""
    if not len(points):
        return True
    d = b - a
    t = np.clip((points - a) @ d / max(float(d @ d), 1e-300), 0.0, 1.0)  # (P,)
    return bool(np.all(((points - a - t[:, None] * d) ** 2).sum(1) > radius * radius))


def auto_resize(band: Band, dt_ref: float, hysteresis: float, min_samples: int, max_samples: int) -> Band:
    """TEB's autoResize: split a time step above dt_ref + hysteresis (halve it above 2 dt_ref, inserting the mean
    pose; else set it to dt_ref and pass the rest on to the next), merge one below dt_ref - hysteresis into its successor
    (dropping the pose between), until nothing changes. Start and goal poses are kept."""
    poses, dts = [p for p in band.poses], list(band.dts)
    for _ in range(100):
        modified = False
        i = 0
        while i < len(dts):
            if dts[i] > dt_ref + hysteresis and len(dts) < max_samples:
                if dts[i] > 2 * dt_ref:
                    half = 0.5 * dts[i]
                    a, b = poses[i], poses[i + 1]
                    mid = np.array([(a[0] + b[0]) / 2, (a[1] + b[1]) / 2, a[2] + te.wrap(b[2] - a[2]) / 2])
                    dts[i] = half
                    poses.insert(i + 1, mid)
                    dts.insert(i + 1, half)
                    modified = True
                    continue  # look at the halved step again
                if i < len(dts) - 1:  # (TEB also clips the last step, losing time; we keep it)
                    dts[i + 1] += dts[i] - dt_ref
                    dts[i] = dt_ref
            elif dts[i] < dt_ref - hysteresis and len(dts) > min_samples:
                if i < len(dts) - 1:
                    dts[i + 1] += dts[i]
                    del dts[i], poses[i + 1]
                else:
                    dts[i - 1] += dts[i]
                    del dts[i], poses[i]
                modified = True
                continue
            i += 1
        if not modified:
            break
    return Band(np.array(poses), np.array(dts))


# --- modes ------------------------------------------------------------------------------------------------------


class Mode(str, Enum):
    SINGLE = "single"
    DUAL = "dual"
    VELOBS = "velobs"
    BACKOFF = "backoff"


class ModeMachine:
    """CoHAN's mode switching on what one cycle sees. `update(v, omega, nearest, nearest_moving)` integrates the
    robot's motion over the last control period (dead reckoning from the measured speed v and the last commanded
    turn rate), then: in backoff, stays until it has reversed `backoff_distance` or spent `backoff_time`;
    otherwise stuck (progress over the last `stuck_time` below `stuck_progress` with a human within
    `stuck_human_range`) gives velocity-obstacle mode, and `blocked_cycles` stuck cycles in a row backoff;
    not stuck: dual band with a moving visible human within `dual_band_range` (nearest_moving), else single."""

    def __init__(self, config: CoHANConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.mode = Mode.SINGLE
        self.pose = np.zeros(3)
        self.blocked = 0
        self._trail = deque([self.pose.copy()], maxlen=int(round(self.config.stuck_time / self.config.control_dt)) + 1)
        self._backoff_from = self.pose.copy()
        self._backoff_cycles = 0

    @property
    def progress(self) -> float:
        """Distance (m) moved over the last stuck_time; +inf until that much history exists."""
        if len(self._trail) < self._trail.maxlen:
            return float("inf")
        return float(np.hypot(*(self._trail[-1][:2] - self._trail[0][:2])))

    def update(self, v: float, omega: float, nearest: float, nearest_moving: float) -> Mode:
        cfg, dt = self.config, self.config.control_dt
        x, y, th = self.pose
        chord = v * dt * np.sinc(omega * dt / (2 * np.pi))
        self.pose = np.array([x + chord * math.cos(th + omega * dt / 2), y + chord * math.sin(th + omega * dt / 2),
                              th + omega * dt])
        self._trail.append(self.pose.copy())
        if self.mode is Mode.BACKOFF:
            self._backoff_cycles += 1
            done = (np.hypot(*(self.pose[:2] - self._backoff_from[:2])) >= cfg.backoff_distance
                    or self._backoff_cycles * dt >= cfg.backoff_time - 1e-9)
            if not done:
                return self.mode
            self._trail.clear()
            self._trail.append(self.pose.copy())
            self.blocked = 0
        if self.progress < cfg.stuck_progress and nearest <= cfg.stuck_human_range:
            self.blocked += 1
            if self.blocked >= cfg.blocked_cycles:
                self.mode, self._backoff_from, self._backoff_cycles = Mode.BACKOFF, self.pose.copy(), 0
            else:
                self.mode = Mode.VELOBS
        else:
            self.blocked = 0
            self.mode = Mode.DUAL if nearest_moving <= cfg.dual_band_range else Mode.SINGLE
        return self.mode


# --- the optimisation -------------------------------------------------------------------------------------------


@dataclass
class Scene:
    """What one optimisation sees (ego frame, float64): LiDAR points (S, 2); the co-planned humans'
    states (H, 4) with their band goals (H, 2); the humans that are dynamic obstacles (D, 4). `tree`: a KD-tree
    of the points (built on first use, shared by the outer iterations' obstacle association)."""

    points: np.ndarray
    agents: np.ndarray
    agent_goals: np.ndarray
    dynamic: np.ndarray
    v0: float = 0.0
    omega0: float = 0.0
    via_points: tuple[np.ndarray, ...] | None = None
    """(V, 2) via-points per band (robot first); None: along the straight line between each band's ends"""

    @cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.points)


def _pose_index(offset: int, i: np.ndarray) -> np.ndarray:
    """(len(i), 3) indices into z of poses i of a band whose poses start at `offset`."""
    return offset + 3 * np.asarray(i)[:, None] + np.arange(3)[None, :]


class TEBOptimizer:
    """Builds and solves the joint problem of the robot's band and the co-planned humans' bands."""

    def __init__(self, config: CoHANConfig):
        self.config = config

    # layout: z = [robot poses (N0*3), robot dts (N0-1), human 1 poses, human 1 dts, ...]
    @staticmethod
    def _layout(bands: list[Band]) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
        z, free, offsets, offset = [], [], [], 0
        for band in bands:
            n = len(band.poses)
            z += [band.poses.ravel(), band.dts]
            f = np.ones(4 * n - 1, bool)
            f[:3], f[3 * (n - 1):3 * n] = False, False  # start and goal poses fixed
            free.append(f)
            offsets.append((offset, offset + 3 * n))
            offset += 4 * n - 1
        return np.concatenate(z), np.concatenate(free), offsets

    def terms(self, bands: list[Band], scene: Scene) -> list[te.Term]:
        """The edges of the bands (robot first) in `scene`: one Term per edge type, the bands' edges of a type
        merged into it (per-edge limits and weights), so that a cycle costs few numpy calls."""
        cfg = self.config
        eps = cfg.penalty_epsilon
        _, _, offsets = self._layout(bands)
        parts: dict[str, list] = {}  # edge type -> [(index (E, K), weights (E, R), per-edge kwargs)]

        def add(name, index, weights, **per_edge):
            E = len(index)
            if E:
                parts.setdefault(name, []).append(
                    (index, np.broadcast_to(np.asarray(weights, np.float64), (E, len(weights))),
                     {k: np.broadcast_to(np.asarray(v, np.float64), (E,) + np.shape(v)[1:] if np.ndim(v) > 1 else (E,))
                      for k, v in per_edge.items()}))

        for b, (band, (po, do)) in enumerate(zip(bands, offsets)):
            robot = b == 0
            n = len(band.poses)
            seg = np.arange(n - 1)
            P = lambda i: _pose_index(po, i)  # noqa: E731
            D = lambda i: (do + np.asarray(i))[:, None]  # noqa: E731
            two = np.concatenate([P(seg), P(seg + 1)], 1)  # (N-1, 6)
            v_max, v_back, w_max = ((cfg.max_vel_x, cfg.max_vel_x_backwards, cfg.max_vel_theta) if robot else
                                    (cfg.max_agent_vel_x, cfg.max_agent_vel_x_backwards, cfg.max_agent_vel_theta))
            acc, alpha = (cfg.acc_lim_x, cfg.acc_lim_theta) if robot else (cfg.agent_acc_lim_x, cfg.agent_acc_lim_theta)
            w_acc = (cfg.weight_acc_lim_x, cfg.weight_acc_lim_theta) if robot else (cfg.weight_agent_acc_lim_x, cfg.weight_agent_acc_lim_theta)
            # velocity, nominal velocity (humans), time-optimal, shortest path (robot), kinematics (forward drive: robot)
            w_seg = ((cfg.weight_max_vel_x, cfg.weight_max_vel_theta, 0.0, cfg.weight_optimaltime, cfg.weight_shortest_path,
                      cfg.weight_kinematics_nh, cfg.weight_kinematics_forward_drive) if robot else
                     (cfg.weight_max_agent_vel_x, cfg.weight_max_agent_vel_theta, cfg.weight_nominal_agent_vel_x,
                      cfg.weight_agent_optimaltime, 0.0, cfg.weight_kinematics_nh, 0.0))
            nominal = 0.0 if robot else float(np.hypot(*scene.agents[b - 1, 2:]))
            add("segment", np.concatenate([two, D(seg)], 1), w_seg, v_max=v_max, v_back=v_back, w_max=w_max,
                nominal=nominal)
            if n >= 3:
                s3 = np.arange(n - 2)
                add("acceleration", np.concatenate([P(s3), P(s3 + 1), P(s3 + 2), D(s3), D(s3 + 1)], 1), w_acc,
                    acc_max=acc, alpha_max=alpha)
            start_v, start_w = (scene.v0, scene.omega0) if robot else (nominal, 0.0)
            add("acceleration_start", np.concatenate([P([0]), P([1]), D([0])], 1), w_acc, v0=start_v, w0=start_w,
                acc_max=acc, alpha_max=alpha)
            # via-points (the scene's, else along the straight line between the band's fixed ends), each on its
            # nearest inner pose
            inner = np.arange(1, n - 1)
            via = (scene.via_points[b] if scene.via_points is not None else
                   straight_via_points(band.poses[0, :2], band.poses[-1, :2], cfg.viapoint_separation))  # (V, 2)
            if len(via) and len(inner):
                near = inner[np.argmin(((band.poses[inner, None, :2] - via[None]) ** 2).sum(-1), axis=0)]
                add("via_point", P(near), [cfg.weight_viapoint if robot else cfg.weight_agent_viapoint], points=via)
            # static obstacles: the k nearest LiDAR points of each inner pose (the scene's KD-tree, built once a cycle)
            radius = cfg.footprint_radius if robot else cfg.agent_radius
            k = min(cfg.obstacles_per_pose, len(scene.points))
            if k and len(inner):
                nearest = np.reshape(scene.tree.query(band.poses[inner, :2], k=k)[1], (len(inner), k))  # (I, k)
                add("obstacle", P(np.repeat(inner, k)), [cfg.weight_obstacle], points=scene.points[nearest.ravel()],
                    radius=radius)
            # dynamic obstacles (robot only): humans at constant velocity at each inner pose's time
            if robot and len(scene.dynamic) and len(inner):
                t = band.times[inner]  # (I,)
                at = scene.dynamic[None, :, :2] + t[:, None, None] * scene.dynamic[None, :, 2:]  # (I, D, 2)
                add("obstacle", P(np.repeat(inner, len(scene.dynamic))), [cfg.weight_dynamic_obstacle],
                    points=at.reshape(-1, 2), radius=cfg.footprint_radius + cfg.agent_radius)
        # human-aware edges, index-aligned between bands
        robot_band, (rpo, rdo) = bands[0], offsets[0]
        near_agent = float(np.min(np.hypot(*scene.agents[:, :2].T))) if len(scene.agents) else np.inf
        for b in range(1, len(bands)):
            hpo, hdo = offsets[b]
            m = min(len(robot_band.poses), len(bands[b].poses))
            i = np.arange(1, m)
            pair = np.concatenate([_pose_index(rpo, i), _pose_index(hpo, i)], 1)
            if near_agent < cfg.agent_robot_safety_range:
                add("safety", pair, [cfg.weight_agent_robot_safety], radius=cfg.footprint_radius + cfg.agent_radius,
                    min_dist=cfg.min_agent_robot_dist)
            s = np.arange(m - 1)
            add("relative_velocity", np.concatenate([_pose_index(rpo, s), _pose_index(rpo, s + 1), (rdo + s)[:, None],
                                                     _pose_index(hpo, s), _pose_index(hpo, s + 1), (hdo + s)[:, None]], 1),
                [cfg.weight_agent_robot_rel_vel])
            add("visibility", pair, [cfg.weight_agent_robot_visibility])
            for c in range(b + 1, len(bands)):
                k2 = np.arange(1, min(len(bands[b].poses), len(bands[c].poses)))
                add("safety", np.concatenate([_pose_index(hpo, k2), _pose_index(offsets[c][0], k2)], 1),
                    [cfg.weight_agent_agent_safety], radius=2 * cfg.agent_radius, min_dist=cfg.min_agent_agent_dist)
        fns = {"segment": (te.edge_segment, dict(eps=eps)), "acceleration": (te.edge_acceleration, dict(eps=eps)),
               "acceleration_start": (te.edge_acceleration_start, dict(eps=eps)), "via_point": (te.edge_via_point, {}),
               "obstacle": (te.edge_obstacle, dict(min_dist=cfg.min_obstacle_dist, eps=eps)),
               "safety": (te.edge_safety, dict(eps=eps)),
               "relative_velocity": (te.edge_relative_velocity, dict(threshold=cfg.rel_vel_cost_threshold, eps=eps)),
               "visibility": (te.edge_visibility, dict(fov=float(np.radians(cfg.fov)),
                                                        threshold=cfg.visibility_cost_threshold, eps=eps))}
        terms = []
        for name, chunks in parts.items():
            fn, const = fns[name]
            kwargs = {k: np.concatenate([c[2][k] for c in chunks]) for k in chunks[0][2]}
            terms.append(te.Term(name, fn, np.concatenate([c[0] for c in chunks]),
                                 np.concatenate([c[1] for c in chunks]), {**const, **kwargs},
                                 te.SEGMENT_COMPONENTS if name == "segment" else None))
        return terms

    @staticmethod
    def _order(bands: list[Band]) -> np.ndarray:
        """A sort key per entry of z: pose i of every band at i, time step i at i + 0.5, so that the bands
        interleave along their index and the normal equations are banded (`teb_edges.Problem`)."""
        keys = []
        for band in bands:
            n = len(band.poses)
            keys += [np.repeat(np.arange(n, dtype=np.float64), 3), np.arange(n - 1) + 0.5]
        return np.concatenate(keys)

    def problem(self, bands: list[Band], scene: Scene) -> te.Problem:
        z, free, _ = self._layout(bands)
        return te.Problem(z, free, self.terms(bands, scene), order=self._order(bands), backend=self.config.backend)

    def optimize(self, bands: list[Band], scene: Scene) -> tuple[list[Band], dict]:
        """TEB's optimizeTEB: outer iterations of (resize, rebuild, solve). Returns the bands and solver info."""
        cfg = self.config
        nfev, cost = 0, float("nan")
        for _ in range(cfg.outer_iterations):
            bands = [auto_resize(b, cfg.dt_ref, cfg.dt_hysteresis, cfg.min_samples, cfg.max_samples) for b in bands]
            prob = self.problem(bands, scene)
            z0, free, offsets = self._layout(bands)
            is_dt = np.zeros(len(z0), bool)
            for band, (po, do) in zip(bands, offsets):
                is_dt[do:do + len(band.dts)] = True
            x0 = z0[prob.free]
            lower = np.where(is_dt[prob.free], cfg.min_dt, -np.inf)
            x0 = np.maximum(x0, lower + 1e-6)
            if cfg.solver == "trf":
                result = least_squares(prob.residuals, x0, jac=prob.jacobian, bounds=(lower, np.inf), method="trf",
                                       max_nfev=cfg.inner_iterations)
                x, stats = result.x, {"nfev": int(result.nfev), "cost": float(2.0 * result.cost)}  # its cost: half
            else:
                x, stats = te.levenberg_marquardt(prob, x0, lower, cfg.inner_iterations)
            nfev += stats["nfev"]
            cost = stats["cost"]
            z = prob.state(x)
            bands = [Band(z[po:do].reshape(-1, 3).copy(), z[do:do + len(b.dts)].copy()) for b, (po, do) in zip(bands, offsets)]
            for band in bands:
                band.poses[:, 2] = te.wrap(band.poses[:, 2])
        return bands, {"nfev": nfev, "cost": cost}


# --- the planner ------------------------------------------------------------------------------------------------


@register_planner("cohan")
class CoHANPlanner:
    name = "cohan"

    def __init__(self, config: CoHANConfig | None = None, basis: BernsteinBasis = DEFAULT_BASIS):
        self.config = config or CoHANConfig()
        self.basis = basis
        self.optimizer = TEBOptimizer(self.config)
        self.modes = ModeMachine(self.config)
        self.reset()

    def reset(self) -> None:
        self._omega = 0.0  # last commanded turn rate (the observation carries only the linear velocity)
        self._behind: np.ndarray | None = None  # the dual-band humans' goal, odometry frame (`_behind_goal`)
        self.modes.reset()

    def _limit(self, v: float, w: float, v0: float) -> tuple[float, float]:
        """(v, omega) within the config's velocity limits, the acceleration one control period allows from
        (v0, the last omega), then the robot's limits."""
        cfg, robot, dt = self.config, self.config.robot, self.config.control_dt
        v = min(max(v, -cfg.max_vel_x_backwards, v0 - cfg.acc_lim_x * dt), cfg.max_vel_x, v0 + cfg.acc_lim_x * dt)
        w = min(max(w, -cfg.max_vel_theta, self._omega - cfg.acc_lim_theta * dt), cfg.max_vel_theta,
                self._omega + cfg.acc_lim_theta * dt)
        v = min(max(v, robot.v_min, v0 - robot.a_max * dt), robot.v_max, v0 + robot.a_max * dt)
        w = min(max(w, -robot.omega_max, self._omega - robot.alpha_max * dt), robot.omega_max,
                self._omega + robot.alpha_max * dt)
        return float(v), float(w)

    def _behind_goal(self, mode: Mode) -> np.ndarray:
        """The dual-band humans' goal (ego frame): behind_distance behind the robot where it was when dual band
        began, fixed in the odometry frame (dead reckoning, `ModeMachine.pose`) while dual band lasts: CoHAN's
        BEHIND_ROBOT prediction computes that pose once (`check_path_`) and keeps it until the prediction resets."""
        pose = self.modes.pose
        c, s = math.cos(pose[2]), math.sin(pose[2])
        if mode is not Mode.DUAL:
            self._behind = None
            return np.array([-self.config.behind_distance, 0.0])
        if self._behind is None:
            self._behind = pose[:2] + self.config.behind_distance * np.array([-c, -s])
        d = self._behind - pose[:2]
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    def scene(self, obs: Observation, mode: Mode) -> Scene:
        """The points and humans one optimisation uses in `mode` (obs sanitized)."""
        cfg = self.config
        peds = obs.peds[obs.peds_mask].astype(np.float64)
        peds = peds[np.argsort(np.hypot(peds[:, 0], peds[:, 1]), kind="stable")][: cfg.num_humans]  # (M, 4)
        points = obs.points[obs.points_mask].astype(np.float64)  # (S, 2)
        agents = np.zeros((0, 4))
        if mode is Mode.DUAL:
            moving = (np.hypot(peds[:, 2], peds[:, 3]) > cfg.moving_speed) & (peds[:, 0] > 0)
            moving &= np.hypot(peds[:, 0], peds[:, 1]) <= cfg.dual_band_range
            chosen = np.flatnonzero(moving)[: cfg.num_agents]
            agents, dynamic = peds[chosen], np.delete(peds, chosen, axis=0)
            dropped = agents  # their LiDAR returns: they have bands
        else:
            dynamic = peds
            dropped = peds if mode is Mode.VELOBS else agents
        if len(dropped) and len(points):
            d = np.hypot(*(points[:, None, :] - dropped[None, :, :2]).transpose(2, 0, 1))  # (S, H)
            points = points[(d > cfg.agent_radius + 0.1).all(1)]
        goals = np.tile(self._behind_goal(mode), (len(agents), 1))
        return Scene(points, agents, goals, dynamic, float(obs.velocity[0]), self._omega)

    def global_plan(self, obs: Observation, subgoal: np.ndarray) -> np.ndarray:
        """CoHAN's global plan, planned afresh each cycle (move_base's global_planner at 5 Hz on their global
        costmap: the static map, its inflation, the agent layers): (L, 2) from the robot (ego origin) to
        `subgoal` (2,) on `path_costmap`, searched by `crowdfm.sim.global_path.GlobalPlanner` (8-connected
        Dijkstra, string-pulled, resampled at the grid's resolution; global_planner's own is Dijkstra on a
        quadratic potential with a gradient path). The straight segment, without a search, when no LiDAR point is
        within inflation_radius of it and no marked human's disk crosses it (the shortest path then), or when no
        path reaches the subgoal on the grid. obs sanitized."""
        cfg = self.config
        points, still = self.costmap_obstacles(obs)
        origin = np.zeros(2)
        if _segment_clear(origin, subgoal, points, cfg.inflation_radius) and _segment_clear(
                origin, subgoal, still, cfg.stopped_agent_radius):
            return polyline(origin, subgoal, cfg.costmap_resolution)
        grid = self.path_costmap(points, still, subgoal)
        try:
            planner = GlobalPlanner(grid, GlobalPlannerConfig(margin=cfg.inflation_radius - cfg.inscribed_radius,
                                                              margin_cost=cfg.inflated_cost, cache_size=1))
            return planner.plan(origin, subgoal)
        except ScenarioError:  # no free cell, or the subgoal walled off
            return polyline(origin, subgoal, cfg.costmap_resolution)

    def costmap_obstacles(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """What the path's costmap holds (obs sanitized): the LiDAR points (S, 2), the static map's stand-in (our
        observation has no map), less the returns of every tracked human (the map holds none), and the centres
        (K, 2) of the non-moving visible humans among the num_humans nearest (the agent layers mark no moving
        human)."""
        cfg = self.config
        peds = obs.peds[obs.peds_mask].astype(np.float64)  # (M, 4)
        points = obs.points[obs.points_mask].astype(np.float64)  # (S, 2)
        if len(peds) and len(points):
            d = np.hypot(*(points[:, None, :] - peds[None, :, :2]).transpose(2, 0, 1))  # (S, M)
            points = points[(d > cfg.agent_radius + 0.1).all(1)]
        near = peds[np.argsort(np.hypot(peds[:, 0], peds[:, 1]), kind="stable")][: cfg.num_humans]
        still = near[(np.hypot(near[:, 2], near[:, 3]) <= cfg.moving_speed) & (near[:, 0] > 0), :2]
        return points, still

    def path_costmap(self, points: np.ndarray, still: np.ndarray, subgoal: np.ndarray) -> OccupancyGrid:
        """The grid (costmap_resolution) over the box of the robot (ego origin) and `subgoal` widened by
        costmap_margin: the cells within inscribed_radius of a cell holding one of `points` (S, 2) (inside the box
        or near it) are lethal,
        those out to inflation_radius inflated (`GlobalPlanner`'s margin cost); the cells whose centre lies within
        stopped_agent_radius of one of `still` (K, 2) lethal too, not inflated (the StaticAgentLayer's STOPPED
        human; it comes after the inflation layer)."""
        cfg = self.config
        res = cfg.costmap_resolution
        lo, hi = np.minimum(0.0, subgoal) - cfg.costmap_margin, np.maximum(0.0, subgoal) + cfg.costmap_margin
        k = int(math.ceil(cfg.inflation_radius / res))  # cells beyond the box whose points still count
        wide = OccupancyGrid.from_points(points, (*(lo - k * res), *(hi + k * res)), res, cfg.inscribed_radius)
        nx, ny = (int(n) for n in np.ceil((hi - lo) / res))
        grid = OccupancyGrid(wide.distance[k:k + nx, k:k + ny], (float(lo[0]), float(lo[1])), res, cfg.inscribed_radius)
        if len(still) and cfg.stopped_agent_radius > 0:
            cells = np.stack(np.meshgrid(*(np.arange(n) for n in grid.shape), indexing="ij"), -1)  # (nx, ny, 2)
            d2 = ((grid.centre_of(cells)[:, :, None, :] - still[None, None]) ** 2).sum(-1)  # (nx, ny, K)
            marked = (d2 <= cfg.stopped_agent_radius ** 2).any(-1)
            grid = OccupancyGrid(np.where(marked, 0.0, grid.distance), grid.origin, grid.resolution, grid.inflation)
        return grid

    def initial_bands(self, obs: Observation, scene: Scene, subgoal: np.ndarray) -> tuple[list[Band], Scene, dict]:
        """The robot's band (robot to subgoal) and the co-planned humans' (to their goals), as `initial_path`
        says; the scene with their via-points; what to report (the global plan)."""
        cfg = self.config
        if cfg.initial_path == "straight":
            bands = [straight_band([0.0, 0.0, 0.0], [*subgoal, math.atan2(subgoal[1], subgoal[0])],
                                   cfg.dt_ref * cfg.max_vel_x, cfg.max_vel_x, cfg.max_vel_theta, cfg.min_samples,
                                   cfg.max_samples)]
            for agent, goal in zip(scene.agents, scene.agent_goals):
                heading = math.atan2(goal[1] - agent[1], goal[0] - agent[0])
                bands.append(straight_band([agent[0], agent[1], heading], [goal[0], goal[1], heading],
                                           cfg.dt_ref * cfg.max_agent_vel_x, cfg.max_agent_vel_x,
                                           cfg.max_agent_vel_theta, cfg.min_samples, cfg.max_samples))
            return bands, scene, {}
        path = self.global_plan(obs, subgoal)  # (L, 2)
        end = path[-1] - path[-2]
        bands = [band_from_path(path, 0.0, math.atan2(end[1], end[0]), cfg.max_vel_x, cfg.max_vel_theta,
                                cfg.min_samples, cfg.teb_init_skip_dist)]
        via = [via_points_along(path, cfg.viapoint_separation)]
        for agent, goal in zip(scene.agents, scene.agent_goals):
            heading = math.atan2(goal[1] - agent[1], goal[0] - agent[0])
            prediction = polyline(agent[:2], goal, cfg.costmap_resolution)  # (CoHAN: the global planner's path)
            bands.append(band_from_path(prediction, heading, heading, cfg.max_agent_vel_x, cfg.max_agent_vel_theta,
                                        cfg.min_samples, cfg.teb_init_skip_dist))
            via.append(via_points_along(prediction, cfg.viapoint_separation))
        return bands, replace(scene, via_points=tuple(via)), {"global_plan": path}

    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        cfg, robot = self.config, self.config.robot
        obs = obs.sanitized()
        v0 = float(obs.velocity[0])
        peds = obs.peds[obs.peds_mask].astype(np.float64)
        peds = peds[np.argsort(np.hypot(peds[:, 0], peds[:, 1]), kind="stable")][: cfg.num_humans]
        dist = np.hypot(peds[:, 0], peds[:, 1])
        moving = (np.hypot(peds[:, 2], peds[:, 3]) > cfg.moving_speed) & (peds[:, 0] > 0)
        mode = self.modes.update(v0, self._omega, float(dist.min()) if len(dist) else np.inf,
                                 float(dist[moving].min()) if moving.any() else np.inf)
        info: dict = {"mode": mode.value}
        times = self.basis.times
        subgoal = obs.subgoal.astype(np.float64)
        reach = float(np.hypot(*subgoal))
        if reach > cfg.local_range:
            subgoal = subgoal * (cfg.local_range / reach)
        if mode is Mode.BACKOFF or np.hypot(*subgoal) < cfg.xy_goal_tolerance:
            target = -cfg.backoff_speed if mode is Mode.BACKOFF else 0.0
            v, w = self._limit(target, 0.0, v0)
            self._omega = w
            left = cfg.backoff_distance if mode is Mode.BACKOFF else 0.0
            path = np.stack([np.clip(v * times, -left, left), np.zeros_like(times)], 1)
            return velocity_plan(path, (v, w), self.basis, obs, robot, feasible=True,
                                  timings={"total": (time.perf_counter() - start) * 1e3}, info=info)
        bands, scene, reported = self.initial_bands(obs, self.scene(obs, mode), subgoal)
        info.update(reported)
        try:
            with np.errstate(all="ignore"):
                bands, solver = self.optimizer.optimize(bands, scene)
            feasible = all(np.all(np.isfinite(b.poses)) and np.all(np.isfinite(b.dts)) for b in bands)
        except (ValueError, np.linalg.LinAlgError) as exc:  # least_squares refusing non-finite residuals
            feasible, solver = False, {"error": str(exc)}
        info.update(solver)
        if not feasible:
            v, w = self._limit(0.0, 0.0, v0)
            self._omega = w
            t = np.minimum(times, max(v0, 0.0) / cfg.acc_lim_x)
            path = np.stack([max(v0, 0.0) * t - 0.5 * cfg.acc_lim_x * t**2, np.zeros_like(t)], 1)
            return velocity_plan(path, None, self.basis, obs, robot, feasible=False,
                                  timings={"total": (time.perf_counter() - start) * 1e3}, info=info)
        band = bands[0]
        ds = band.poses[1, :2] - band.poses[0, :2]
        forward = ds[0] * math.cos(band.poses[0, 2]) + ds[1] * math.sin(band.poses[0, 2])
        v_band = math.copysign(float(np.hypot(*ds)), forward) / band.dts[0]
        w_band = float(te.wrap(band.poses[1, 2] - band.poses[0, 2])) / band.dts[0]
        v, w = self._limit(v_band, w_band, v0)
        self._omega = w
        t = band.times
        path = np.stack([np.interp(times, t, band.poses[:, 0]), np.interp(times, t, band.poses[:, 1])], 1)  # (N, 2)
        info.update(band=band.poses.copy(), band_dts=band.dts.copy(), human_bands=[b.poses.copy() for b in bands[1:]],
                    band_command=(v_band, w_band))
        return velocity_plan(path, (v, w), self.basis, obs, robot, feasible=True,
                              timings={"total": (time.perf_counter() - start) * 1e3}, info=info)

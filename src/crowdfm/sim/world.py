"""The closed-loop world: a scenario, its PEDSIM crowd, the robot, the LiDAR, the tracker and the global path.

    world = World(load_scenario("cumberland_35"))
    obs = world.reset(seed=0)
    while True:
        obs, outcome = world.step(v, omega)      # one 0.1 s control step = `substeps` simulation steps
        if outcome: break                         # "success" | "collision_pedestrian" | "collision_wall" | "timeout"

The outcome is checked at every simulation substep (docs/ARCHITECTURE.md "The world"); every substep is recorded in
`frames`, so a trace holds everything needed to recompute the outcome. Within one substep a collision is
reported before a success (the conservative reading). In a world with sources and sinks the number of pedestrians
changes: each frame holds the crowd's rows with their `ids`, the LiDAR sees and the tracker reports the valid ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from crowdfm.errors import ConfigError, CrowdFMError, ScenarioError
from crowdfm.observation import NUM_POINTS, Observation
from crowdfm.sim.crowd import Crowd, CrowdConfig
from crowdfm.sim.global_path import GlobalPlanner, OccupancyGrid, subgoal_on_path
from crowdfm.sim.lidar import Lidar, LidarConfig
from crowdfm.sim.perception import TrackerConfig, downsample_points, track_pedestrians, world_to_ego
from crowdfm.robot import RobotSpec
from crowdfm.sensors import RawSensors
from crowdfm.sim.robot import Robot
from crowdfm.sim.scenario import Scenario

OUTCOMES = ("success", "collision_pedestrian", "collision_wall", "timeout")


@dataclass(frozen=True)
class WorldConfig:
    control_dt: float = 0.1
    """seconds per control step (planning at 10 Hz)"""
    substeps: int = 4
    """simulation steps per control step (0.025 s each: PEDSIM runs at 25 Hz, we at 40 Hz)"""
    time_limit: float = 150.0
    """episode time limit in seconds (timeout after it)"""
    goal_radius: float = 1.0
    """success when the robot centre is within this distance of the goal"""
    ped_collision_distance: float = 0.5
    """collision with a pedestrian when centre distance is below this (CrowdSurfer's metric)"""
    ped_body_radius: float = 0.2
    """radius of a pedestrian's body as the LiDAR sees it"""
    voxel: float = 0.16
    """voxel size of the point-cloud downsampling, m"""
    num_points: int = NUM_POINTS
    """point-cloud points kept (nearest first)"""
    subgoal_distance: float = 3.0
    """subgoal lookahead along the global path, m"""
    replan_distance: float = 1.5
    """re-plan the global path when the robot is farther than this from it, m"""
    grid_resolution: float = 0.1
    """global-path grid cell size, m"""
    robot: RobotSpec = field(default_factory=RobotSpec)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    crowd: CrowdConfig = field(default_factory=CrowdConfig)

    def __post_init__(self):
        for name in ("control_dt", "time_limit", "goal_radius", "ped_collision_distance", "voxel", "subgoal_distance",
                     "replan_distance", "grid_resolution", "ped_body_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"WorldConfig.{name} must be a positive number, got {v!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ConfigError(f"WorldConfig.substeps must be an integer >= 1, got {self.substeps!r}")
        if not (isinstance(self.num_points, int) and self.num_points >= 1):
            raise ConfigError(f"WorldConfig.num_points must be an integer >= 1, got {self.num_points!r}")

    @property
    def dt(self) -> float:
        return self.control_dt / self.substeps


def point_segment_distance(p: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance from point p (2,) to each segment of walls (W, 4): (W,)."""
    a, b = walls[:, :2], walls[:, 2:]
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    s = np.clip(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0, 1.0)
    return np.linalg.norm(a + s[:, None] * ab - p, axis=1)


class World:
    def __init__(self, scenario: Scenario, config: WorldConfig | None = None):
        self.scenario = scenario
        self.config = config or WorldConfig()
        if scenario.start is None or scenario.goal is None:
            raise ScenarioError(f"scenario {scenario.name!r} has no robot start/goal: pass start and goal")
        self.lidar = Lidar(self.config.lidar)
        self.robot = Robot(self.config.robot)
        try:
            grid = OccupancyGrid.from_walls(scenario.walls, scenario.bounds, resolution=self.config.grid_resolution,
                                            inflation=self.config.robot.radius)
        except ScenarioError as e:
            raise ScenarioError(f"scenario {scenario.name} ({scenario.source}): {e}") from None
        self.global_planner = GlobalPlanner(grid)
        self.global_path = np.zeros((0, 2))
        self.frames: list[dict] = []
        self.time = 0.0
        self.outcome: str | None = None
        self.crowd: Crowd | None = None
        self.last_ranges: np.ndarray | None = None
        """(beams,) the LiDAR scan of the last `observe()`"""

    # ------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> Observation:
        ss = np.random.SeedSequence(seed)
        crowd_ss, lidar_ss, track_ss = ss.spawn(3)
        self._lidar_rng = np.random.default_rng(lidar_ss)
        self._track_rng = np.random.default_rng(track_ss)
        self.crowd = Crowd(self.scenario, np.random.default_rng(crowd_ss), self.config.crowd)
        start, goal = np.asarray(self.scenario.start, float), np.asarray(self.scenario.goal, float)
        try:
            self.global_path = self.global_planner.plan(start, goal)
        except ScenarioError as e:
            sc = self.scenario
            raise ScenarioError(f"scenario {sc.name} ({sc.source}): {e} (start from: {sc.start_from or 'given'}, goal "
                                f"from: {sc.goal_from or 'given'}); give others with --start X Y / --goal X Y, or "
                                "--start auto / --goal auto") from None
        self.shortest_path_length = float(np.sum(np.linalg.norm(np.diff(self.global_path, axis=0), axis=1)))
        ahead = subgoal_on_path(self.global_path, start, 1.0) - start
        theta = float(np.arctan2(ahead[1], ahead[0])) if np.linalg.norm(ahead) > 1e-6 else 0.0
        self.robot.reset((start[0], start[1], theta))
        self.time = 0.0
        self.outcome = None
        self.frames = []
        self._record()
        return self.observe()

    def step(self, v: float, omega: float) -> tuple[Observation, str | None]:
        """Apply (v, omega) for one control step; returns the new observation and the outcome (None while running)."""
        if self.crowd is None:
            raise CrowdFMError("World.step called before World.reset")
        if self.outcome is not None:
            raise CrowdFMError(f"World.step called after the episode ended ({self.outcome}); call reset")
        if not (np.isfinite(v) and np.isfinite(omega)):
            raise CrowdFMError(f"action must be finite, got v={v!r}, omega={omega!r}")
        dt = self.config.dt
        for _ in range(self.config.substeps):
            self.crowd.step(dt, robot_position=self.robot.position.copy(), robot_velocity=self.robot.velocity_world,
                            robot_radius=self.config.robot.radius)
            self.robot.step(v, omega, dt)
            self.time += dt
            self._record()
            self.outcome = self._check_outcome()
            if self.outcome is not None:
                break
        return self.observe(), self.outcome

    # ------------------------------------------------------------------------------------------------
    def _record(self) -> None:
        self.frames.append({
            "t": self.time,
            "robot": self.robot.pose.copy(),
            "peds": self.crowd.positions.copy(),
            "ped_valid": self.crowd.valid.copy(),
            "ped_ids": self.crowd.ids.copy(),
        })

    def _check_outcome(self) -> str | None:
        cfg = self.config
        p = self.robot.position
        crowd = self.crowd
        if np.any(crowd.valid):
            d = np.linalg.norm(crowd.positions[crowd.valid] - p, axis=1)
            if d.min() < cfg.ped_collision_distance:
                return "collision_pedestrian"
        if len(self.scenario.walls) and point_segment_distance(p, self.scenario.walls).min() < cfg.robot.radius:
            return "collision_wall"
        if np.linalg.norm(p - self.scenario.goal) < cfg.goal_radius:
            return "success"
        if self.time >= cfg.time_limit - 1e-9:
            return "timeout"
        return None

    def observe(self) -> Observation:
        cfg = self.config
        pose = self.robot.pose
        crowd = self.crowd
        centres = crowd.positions[crowd.valid]
        radii = np.full(len(centres), cfg.ped_body_radius)
        ranges = self.lidar.scan(pose, self.scenario.walls, centres, radii, rng=self._lidar_rng)
        self.last_ranges = ranges  # (beams,) for raw_sensors()
        points, points_mask = downsample_points(self.lidar.points(ranges), voxel=cfg.voxel, num_points=cfg.num_points)
        peds, peds_mask = track_pedestrians(pose, crowd.positions, crowd.velocities, crowd.valid, cfg.tracker,
                                            self._track_rng)
        position = self.robot.position
        if len(self.global_path) and np.min(np.linalg.norm(self.global_path - position, axis=1)) > cfg.replan_distance:
            self.global_path = self.global_planner.plan(position, np.asarray(self.scenario.goal, float))
        subgoal_w = subgoal_on_path(self.global_path, position, cfg.subgoal_distance)
        subgoal = world_to_ego(pose, subgoal_w)
        goal = world_to_ego(pose, np.asarray(self.scenario.goal, float))
        n = float(np.linalg.norm(subgoal))
        heading = subgoal / n if n > 1e-6 else np.array([1.0, 0.0])
        return Observation(
            points=points,
            points_mask=points_mask,
            peds=peds,
            peds_mask=peds_mask,
            heading=heading,
            subgoal=subgoal,
            goal=goal,
            velocity=np.array([self.robot.v, 0.0]),
            acceleration=np.array([self.robot.accel, self.robot.v * self.robot.omega]),
        )

    def raw_sensors(self) -> RawSensors:
        """The sensor frame behind the last `observe()` (`crowdfm.sensors`): its LiDAR scan, every valid
        pedestrian (ground truth, as DRL-VO's training used) and the global path, in the ego frame."""
        if self.crowd is None:
            raise CrowdFMError("World.raw_sensors called before World.reset")
        pose, crowd, lidar = self.robot.pose, self.crowd, self.lidar
        rot = np.array([[np.cos(pose[2]), -np.sin(pose[2])], [np.sin(pose[2]), np.cos(pose[2])]])
        people = np.concatenate([(crowd.positions[crowd.valid] - pose[:2]) @ rot, crowd.velocities[crowd.valid] @ rot],
                                axis=1)  # (P, 4) ego frame
        return RawSensors(ranges=self.last_ranges.copy(), angle_min=lidar.start, angle_increment=lidar.step,
                          range_max=lidar.config.range, people=people, path=world_to_ego(pose, self.global_path))



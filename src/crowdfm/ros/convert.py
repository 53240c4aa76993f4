"""From what a ROS robot publishes to the planner's `Observation`, with the project's own perception helpers.

Plain numpy: nothing here imports rospy, so it is unit-tested without ROS (against `World.observe()` for the same
scene, tests/ros/test_convert.py). The node (`crowdfm.ros.node`) unpacks messages into these arrays:

- `scan_points`: a `sensor_msgs/LaserScan`'s ranges -> ego-frame points of the returns (REP 117: a range outside
  [range_min, range_max) or not finite is no return), moved by the laser's mounting pose on the robot.
- `build_observation`: robot pose and speed (odometry), scan points, tracked people (positions and velocities in
  the planning frame), the global path and the goal -> `Observation`, exactly as `sim.world.World.observe` builds
  it: `downsample_points` (voxel 0.16 m, the 100 nearest), `track_pedestrians` (the 10 nearest), the subgoal
  `subgoal_distance` ahead on the path (`subgoal_on_path`), `world_to_ego`.
- `grid_from_map`: a `nav_msgs/OccupancyGrid`'s cells -> the project's `OccupancyGrid` (for `GlobalPlanner`).
- 2D poses: `yaw_of` / `quaternion_of` and `compose` for the planar part of a transform.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.observation import NUM_PEDS, NUM_POINTS, Observation
from crowdfm.sim.global_path import OccupancyGrid, subgoal_on_path
from crowdfm.sim.perception import TrackerConfig, downsample_points, track_pedestrians, world_to_ego


@dataclass(frozen=True)
class PerceptionConfig:
    """How the node turns its inputs into an Observation (the simulator's `WorldConfig` defaults)."""

    voxel: float = 0.16
    """voxel size of the point-cloud downsampling, m"""
    num_points: int = NUM_POINTS
    """points kept (nearest first)"""
    num_peds: int = NUM_PEDS
    """tracks kept (nearest first)"""
    tracker_range: float = 10.0
    """people farther than this from the robot are ignored, m"""
    subgoal_distance: float = 3.0
    """subgoal lookahead along the global path, m"""

    def __post_init__(self):
        for name in ("voxel", "tracker_range", "subgoal_distance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"parameter {name} must be a positive number, got {v!r}")
        for name in ("num_points", "num_peds"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ConfigError(f"parameter {name} must be an integer >= 1, got {v!r}")


def yaw_of(x: float, y: float, z: float, w: float) -> float:
    """Yaw (rad) of the quaternion (x, y, z, w): the rotation about z of its planar part."""
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def quaternion_of(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation by `yaw` about z."""
    return 0.0, 0.0, float(np.sin(yaw / 2.0)), float(np.cos(yaw / 2.0))


def compose(a, b) -> np.ndarray:
    """The 2D pose a * b (both (3,) = x, y, yaw): b expressed in a's parent frame."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c, s = np.cos(a[2]), np.sin(a[2])
    yaw = (a[2] + b[2] + np.pi) % (2 * np.pi) - np.pi
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], yaw])


def transform_points(pose, xy) -> np.ndarray:
    """Points (n, 2) in a frame whose pose in the parent is `pose` (3,) -> parent frame."""
    pose = np.asarray(pose, np.float64)
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return xy @ np.array([[c, s], [-s, c]]) + pose[:2]


def rotate_vectors(yaw: float, v) -> np.ndarray:
    """Vectors (n, 2) rotated by `yaw` (velocities between frames: no translation)."""
    v = np.asarray(v, np.float64).reshape(-1, 2)
    c, s = np.cos(yaw), np.sin(yaw)
    return v @ np.array([[c, s], [-s, c]])


def scan_points(ranges, angle_min: float, angle_increment: float, range_min: float, range_max: float,
                laser_pose=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Ego-frame points (n, 2) float64 of the scan's returns.

    ranges (B,); beam i points along angle_min + i * angle_increment in the laser frame, whose pose on the robot
    is `laser_pose` (3,) = (x, y, yaw) in the base frame. A range is a return when finite and in
    [range_min, range_max) (the simulator's LiDAR reports `range` for no return, and publishes inf)."""
    r = np.asarray(ranges, np.float64).reshape(-1)
    if not (np.isfinite(angle_min) and np.isfinite(angle_increment)):
        raise CrowdFMError(f"LaserScan angle_min and angle_increment must be finite, got {angle_min!r}, "
                           f"{angle_increment!r}")
    angles = angle_min + angle_increment * np.arange(len(r))  # (B,)
    with np.errstate(invalid="ignore"):
        hit = np.isfinite(r) & (r >= range_min) & (r < range_max)
    pts = r[hit, None] * np.stack([np.cos(angles[hit]), np.sin(angles[hit])], axis=1)  # (n, 2) laser frame
    return transform_points(laser_pose, pts)


def build_observation(pose, v: float, omega: float, accel: float, points, people_xy, people_vel, path, goal,
                      config: PerceptionConfig = PerceptionConfig()) -> Observation:
    """The planner's Observation, built as `World.observe` builds it.

    pose (3,) robot (x, y, yaw) in the planning frame; v, omega its speed and turn rate; accel its forward
    acceleration; points (n, 2) ego-frame scan points (`scan_points`); people_xy, people_vel (P, 2) tracked people
    in the planning frame; path (L, 2) the global path in the planning frame (one point: the goal itself, straight
    there); goal (2,) in the planning frame."""
    pose = np.asarray(pose, np.float64)
    pts, pts_mask = downsample_points(np.asarray(points, np.float64).reshape(-1, 2), voxel=config.voxel,
                                      num_points=config.num_points)
    people_xy = np.asarray(people_xy, np.float64).reshape(-1, 2)
    people_vel = np.asarray(people_vel, np.float64).reshape(-1, 2)
    valid = np.all(np.isfinite(people_xy), axis=1) & np.all(np.isfinite(people_vel), axis=1)
    people_xy, people_vel = np.where(valid[:, None], people_xy, 0.0), np.where(valid[:, None], people_vel, 0.0)
    peds, peds_mask = track_pedestrians(pose, people_xy, people_vel, valid,
                                        TrackerConfig(num_peds=config.num_peds, range=config.tracker_range))
    goal = np.asarray(goal, np.float64)
    subgoal_w = subgoal_on_path(path, pose[:2], config.subgoal_distance)
    subgoal = world_to_ego(pose, subgoal_w)
    n = float(np.linalg.norm(subgoal))
    return Observation(
        points=pts, points_mask=pts_mask, peds=peds, peds_mask=peds_mask,
        heading=subgoal / n if n > 1e-6 else np.array([1.0, 0.0]),
        subgoal=subgoal, goal=world_to_ego(pose, goal),
        velocity=np.array([v, 0.0]), acceleration=np.array([accel, v * omega]),
    )


def grid_from_map(data, width: int, height: int, resolution: float, origin, inflation: float,
                  occupied_threshold: int = 50, unknown_occupied: bool = True) -> OccupancyGrid:
    """A `nav_msgs/OccupancyGrid` (row-major `data` of height x width values in [-1, 100], cell (0, 0) at
    `origin` (x, y, yaw = 0)) -> the project's OccupancyGrid inflated by `inflation` (the robot radius). A cell is
    a wall when its value >= occupied_threshold, or unknown (-1) and `unknown_occupied`."""
    from scipy import ndimage

    origin = np.asarray(origin, np.float64).reshape(-1)
    if origin.shape != (3,) or abs(origin[2]) > 1e-6:
        raise ConfigError(f"map origin must be (x, y, yaw=0) (a rotated map is not supported), got {origin.tolist()}")
    cells = np.asarray(data, np.int16).reshape(-1)
    if cells.shape != (width * height,):
        raise CrowdFMError(f"map data must hold width*height = {width * height} cells, got {cells.shape[0]}")
    grid = cells.reshape(height, width).T  # [ix, iy]
    wall = (grid >= occupied_threshold) | ((grid < 0) & unknown_occupied)
    distance = ndimage.distance_transform_edt(~wall, sampling=resolution) if wall.any() else np.full(wall.shape, np.inf)
    return OccupancyGrid(distance=distance, origin=(float(origin[0]), float(origin[1])), resolution=float(resolution),
                         inflation=float(inflation))


class VelocityEstimator:
    """Velocities of tracks that report positions only (leg_tracker's PersonArray): per id, the finite difference
    of its last two positions, smoothed (exponential, `alpha` of the new estimate); ids unseen for `forget` s are
    dropped. A new id has velocity 0."""

    def __init__(self, alpha: float = 0.5, forget: float = 1.0):
        self.alpha, self.forget = alpha, forget
        self._tracks: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}  # id -> (t, position, velocity)

    def update(self, t: float, ids, positions) -> np.ndarray:
        """Velocities (P, 2) for the tracks `ids` (P,) at `positions` (P, 2) observed at time `t` (s)."""
        positions = np.asarray(positions, np.float64).reshape(-1, 2)
        out = np.zeros_like(positions)
        for k, (i, p) in enumerate(zip(ids, positions)):
            old = self._tracks.get(int(i))
            vel = np.zeros(2)
            if old is not None and t > old[0]:
                vel = self.alpha * (p - old[1]) / (t - old[0]) + (1 - self.alpha) * old[2]
            elif old is not None:
                vel = old[2]
            self._tracks[int(i)] = (t, p.copy(), vel)
            out[k] = vel
        self._tracks = {i: s for i, s in self._tracks.items() if t - s[0] <= self.forget}
        return out

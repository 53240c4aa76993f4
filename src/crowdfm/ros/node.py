"""`crowdfm ros-node`: any registered planner on a ROS 1 robot.

Subscribes (relative names, remap as usual):

    scan     sensor_msgs/LaserScan        the 2D LiDAR (its frame placed on the robot by tf, else taken as the base)
    odom     nav_msgs/Odometry            the robot's pose and (v, omega)
    people   ~people_type                 tracked people: pedsim_msgs/AgentStates (pedsim), people_msgs/People
                                          (people) or leg_tracker/PersonArray (leg_tracker; velocities estimated)
    goal     geometry_msgs/PoseStamped    the goal (rviz's "2D Nav Goal": remap goal:=/move_base_simple/goal)
    plan     nav_msgs/Path                optional global path; else the node's own grid path on `map`
    map      nav_msgs/OccupancyGrid       optional; without plan or map the subgoal is on the straight line

Publishes, every 1 / ~rate s (10 Hz, ROS time: /use_sim_time is honoured):

    cmd_vel       geometry_msgs/Twist              linear.x = v, angular.z = omega; zero when stopped
    ~trajectory   nav_msgs/Path                    the chosen trajectory (5 s), planning frame
    ~candidates   visualization_msgs/MarkerArray   the candidate trajectories, planning frame
    /diagnostics  diagnostic_msgs/DiagnosticArray  cycle and planning time (ms), safe flag, why (v, omega)

It stops the robot (zero Twist) when the scan or the odometry is older than ~stale_timeout (0.5 s), when there is
no goal yet, and within ~goal_tolerance of the goal. Frames: the planning frame is ~global_frame (default: the
odometry's frame); other frames (scan, people, goal, plan, map) are moved into it with tf2 when tf2 is importable
(~use_tf), otherwise they are taken to be the odometry frame. The Observation is built by `crowdfm.ros.convert`
with the simulator's own perception helpers.

Parameters (private): ~planner (crowdfm), ~planner_config (list of KEY=VALUE strings, or one string of them
separated by spaces; as `crowdfm run --planner-config`), ~rate (10), ~stale_timeout (0.5), ~goal_tolerance (0.5),
~global_frame (""), ~base_frame (base_link), ~people_type (pedsim), ~use_tf (true), ~voxel (0.16), ~num_points
(100), ~num_peds (10), ~tracker_range (10), ~subgoal_distance (3), ~replan_distance (1.5), ~torch_threads (1),
~sync_timeout (0.05: with /use_sim_time, how long a cycle waits for the scan and odometry of its own time).
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import tyro

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.ros import require_rospy
from crowdfm.ros.convert import (PerceptionConfig, VelocityEstimator, build_observation, compose, grid_from_map,
                                 rotate_vectors, scan_points, transform_points, yaw_of)
from crowdfm.ros.sim import _param


def planner_overrides(value) -> dict:
    """The ~planner_config parameter (a list of KEY=VALUE strings, or one string of them) -> overrides."""
    from crowdfm.eval.runner import parse_overrides

    if isinstance(value, str):
        items = tuple(value.split())
    elif isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        items = tuple(value)
    else:
        raise ConfigError(f"parameter ~planner_config must be a list of KEY=VALUE strings, got {value!r}")
    return parse_overrides(items)


class Stamped:
    """The latest message of a topic, the ROS time it counts from and its arrival."""

    def __init__(self, msg, received):
        self.msg, self.received = msg, received
        stamp = getattr(getattr(msg, "header", None), "stamp", None)
        # the header stamp when it is set and not ahead of the arrival (clocks in step), else the arrival time
        ok = stamp is not None and not stamp.is_zero() and (stamp - received).to_sec() <= 0.1
        self.time = stamp if ok else received


class RosNode:
    def __init__(self, rospy):
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        from geometry_msgs.msg import Point, PoseStamped, Twist
        from nav_msgs.msg import OccupancyGrid as GridMsg
        from nav_msgs.msg import Odometry, Path
        from sensor_msgs.msg import LaserScan
        from visualization_msgs.msg import Marker, MarkerArray

        from crowdfm.eval.runner import build_planner
        from crowdfm.planning.controller import Controller
        from crowdfm.robot import RobotSpec
        from crowdfm.ros.msgs import people_class

        self.rospy = rospy
        p = lambda name, default, kind: _param(rospy, name, default, kind)  # noqa: E731
        self.planner_name = p("planner", "crowdfm", str)
        self.planner = build_planner(self.planner_name, planner_overrides(rospy.get_param("~planner_config", [])))
        if "torch" in sys.modules:
            from crowdfm.threads import set_torch_threads

            set_torch_threads(p("torch_threads", 1, int))
        self.robot = getattr(getattr(self.planner, "config", None), "robot", None) or RobotSpec()
        if not isinstance(self.robot, RobotSpec):
            self.robot = RobotSpec()
        self.controller = Controller(robot=self.robot)
        self.rate = p("rate", 10.0, float)
        self.stale_timeout = p("stale_timeout", 0.5, float)
        self.goal_tolerance = p("goal_tolerance", 0.5, float)
        self.global_frame = p("global_frame", "", str)
        self.base_frame = p("base_frame", "base_link", str)
        self.people_type = p("people_type", "pedsim", str)
        self.replan_distance = p("replan_distance", 1.5, float)
        self.sync_timeout = p("sync_timeout", 0.05, float)
        for name in ("rate", "stale_timeout", "goal_tolerance", "replan_distance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"parameter ~{name} must be > 0, got {getattr(self, name)!r}")
        self.perception = PerceptionConfig(
            voxel=p("voxel", 0.16, float), num_points=p("num_points", 100, int), num_peds=p("num_peds", 10, int),
            tracker_range=p("tracker_range", 10.0, float), subgoal_distance=p("subgoal_distance", 3.0, float))
        self.sim_time = bool(rospy.get_param("/use_sim_time", False))
        self.tf = None
        if p("use_tf", True, bool):
            try:
                import tf2_ros

                self.tf = tf2_ros.Buffer()
                self._tf_listener = tf2_ros.TransformListener(self.tf)
            except ImportError:
                rospy.logwarn("crowdfm ros-node: tf2_ros is not importable: every frame is taken as the odometry frame")

        self._m = {"Twist": Twist, "Path": Path, "PoseStamped": PoseStamped, "Marker": Marker,
                   "MarkerArray": MarkerArray, "Point": Point, "DiagnosticArray": DiagnosticArray,
                   "DiagnosticStatus": DiagnosticStatus, "KeyValue": KeyValue}
        self._lock = threading.Lock()
        self.scan = self.odom = self.people = self.goal = self.plan_msg = self.map_msg = None
        self._accel, self._last_odom = 0.0, None
        self._velocities = VelocityEstimator()
        self._grid_planner = self._grid_path = None
        self._grid_goal = None
        self._warned: set[str] = set()
        self.last_reason = None
        self.pub_cmd = rospy.Publisher("cmd_vel", Twist, queue_size=1)
        self.pub_traj = rospy.Publisher("~trajectory", Path, queue_size=1)
        self.pub_cands = rospy.Publisher("~candidates", MarkerArray, queue_size=1)
        self.pub_diag = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=1)
        self._subs = [
            rospy.Subscriber("scan", LaserScan, self._store("scan"), queue_size=1),
            rospy.Subscriber("odom", Odometry, self._on_odom, queue_size=1),
            rospy.Subscriber("people", people_class(self.people_type), self._store("people"), queue_size=1),
            rospy.Subscriber("goal", PoseStamped, self._on_goal, queue_size=1),
            rospy.Subscriber("plan", Path, self._store("plan_msg"), queue_size=1),
            rospy.Subscriber("map", GridMsg, self._store("map_msg"), queue_size=1),
        ]
        self.timer = rospy.Timer(rospy.Duration(1.0 / self.rate), self._cycle)

    # inputs ----------------------------------------------------------------------------------------
    def _store(self, name: str):
        def callback(msg):
            with self._lock:
                setattr(self, name, Stamped(msg, self.rospy.get_rostime()))
        return callback

    def _on_odom(self, msg) -> None:
        now = self.rospy.get_rostime()
        with self._lock:
            v, t = float(msg.twist.twist.linear.x), msg.header.stamp.to_sec()
            if self._last_odom is not None and t > self._last_odom[0]:
                self._accel = (v - self._last_odom[1]) / (t - self._last_odom[0])
            self._last_odom = (t, v)
            self.odom = Stamped(msg, now)

    def _on_goal(self, msg) -> None:
        with self._lock:
            self.goal = Stamped(msg, self.rospy.get_rostime())
        self.planner.reset()

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.rospy.logwarn("crowdfm ros-node: " + text)

    def _transform(self, target: str, source: str):
        """The 2D pose (x, y, yaw) of frame `source` in frame `target`; None when tf cannot tell."""
        if not source or source.lstrip("/") == target.lstrip("/"):
            return np.zeros(3)
        if self.tf is None:
            self._warn_once(f"{source}>{target}", f"no tf2: taking frame {source!r} as {target!r}")
            return np.zeros(3)
        try:
            t = self.tf.lookup_transform(target.lstrip("/"), source.lstrip("/"), self.rospy.Time(0))
        except Exception as e:  # tf2 lookup, connectivity, extrapolation errors
            self.rospy.logwarn_throttle(2.0, f"crowdfm ros-node: no transform {source} -> {target}: {e}")
            return None
        q, tr = t.transform.rotation, t.transform.translation
        return np.array([tr.x, tr.y, yaw_of(q.x, q.y, q.z, q.w)])

    # one cycle -------------------------------------------------------------------------------------
    def _cycle(self, event=None) -> None:
        rospy = self.rospy
        t0 = time.perf_counter()
        now = rospy.get_rostime()
        if self.sim_time:  # wait (briefly) for the scan and odometry of this very time
            deadline = time.monotonic() + self.sync_timeout
            while time.monotonic() < deadline:
                with self._lock:
                    if all(s is not None and s.time >= now for s in (self.scan, self.odom)):
                        break
                time.sleep(0.001)
        try:
            reason, v, w, plan, pose, frame = self._decide(now)
        except CrowdFMError as e:
            rospy.logwarn_throttle(2.0, f"crowdfm ros-node: {e}")
            reason, v, w, plan, pose, frame = f"error: {e}", 0.0, 0.0, None, None, None
        twist = self._m["Twist"]()
        twist.linear.x, twist.angular.z = v, w
        self.pub_cmd.publish(twist)
        self.last_reason = reason
        if plan is not None:
            self._publish_plan(plan, pose, frame, now)
        self._publish_diagnostics(reason, v, w, plan, (time.perf_counter() - t0) * 1e3)

    def _decide(self, now):
        """(reason, v, omega, plan or None, robot pose, planning frame) for this cycle."""
        with self._lock:
            scan, odom, people, goal = self.scan, self.odom, self.people, self.goal
            plan_msg, map_msg, accel = self.plan_msg, self.map_msg, self._accel
        stale = self.rospy.Duration.from_sec(self.stale_timeout)
        if odom is None or now - odom.time > stale:
            return "stale odometry", 0.0, 0.0, None, None, None
        if scan is None or now - scan.time > stale:
            return "stale scan", 0.0, 0.0, None, None, None
        if goal is None:
            return "no goal", 0.0, 0.0, None, None, None
        frame = self.global_frame or odom.msg.header.frame_id
        o = odom.msg.pose.pose
        to_frame = self._transform(frame, odom.msg.header.frame_id)
        goal_tf = self._transform(frame, goal.msg.header.frame_id)
        laser = self._transform(self.base_frame, scan.msg.header.frame_id)
        if to_frame is None or goal_tf is None or laser is None:
            return "no transform", 0.0, 0.0, None, None, None
        pose = compose(to_frame, [o.position.x, o.position.y,
                                  yaw_of(o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w)])
        g = goal.msg.pose.position
        goal_xy = transform_points(goal_tf, [g.x, g.y])[0]
        if np.hypot(*(goal_xy - pose[:2])) < self.goal_tolerance:
            return "goal reached", 0.0, 0.0, None, None, None
        s = scan.msg
        points = scan_points(s.ranges, s.angle_min, s.angle_increment, s.range_min, s.range_max, laser)
        xy, vel = self._people(people, frame, now)
        path = self._path(plan_msg, map_msg, frame, pose, goal_xy)
        t = odom.msg.twist.twist
        obs = build_observation(pose, float(t.linear.x), float(t.angular.z), accel, points, xy, vel, path, goal_xy,
                                self.perception)
        plan = self.planner.plan(obs)
        v, w = self.controller.command(plan)
        return self.controller.last_reason, v, w, plan, pose, frame

    def _people(self, people, frame: str, now):
        from crowdfm.ros.msgs import people_arrays

        empty = np.zeros((0, 2))
        if people is None or now - people.time > self.rospy.Duration.from_sec(self.stale_timeout):
            return empty, empty
        ids, xy, vel = people_arrays(self.people_type, people.msg)
        tf = self._transform(frame, people.msg.header.frame_id)
        if tf is None:
            return empty, empty
        xy = transform_points(tf, xy)
        if vel is None:
            vel = self._velocities.update(people.time.to_sec(), ids, xy)
        else:
            vel = rotate_vectors(tf[2], vel)
        return xy, vel

    def _path(self, plan_msg, map_msg, frame: str, pose, goal_xy) -> np.ndarray:
        """The global path in the planning frame: the `plan` topic's, else a grid path on `map`, else the straight
        line to the goal."""
        if plan_msg is not None and len(plan_msg.msg.poses):
            tf = self._transform(frame, plan_msg.msg.header.frame_id)
            if tf is not None:
                return transform_points(tf, [(q.pose.position.x, q.pose.position.y) for q in plan_msg.msg.poses])
        if map_msg is not None:
            path = self._map_path(map_msg, frame, pose, goal_xy)
            if path is not None:
                return path
        return np.stack([pose[:2], goal_xy])

    def _map_path(self, map_msg, frame, pose, goal_xy):
        from crowdfm.sim.global_path import GlobalPlanner

        if self._grid_planner is None or self._grid_planner[0] is not map_msg.msg:
            tf = self._transform(frame, map_msg.msg.header.frame_id)
            info = map_msg.msg.info
            o = info.origin
            origin = compose(tf if tf is not None else np.zeros(3),
                             [o.position.x, o.position.y, yaw_of(o.orientation.x, o.orientation.y, o.orientation.z,
                                                                 o.orientation.w)])
            grid = grid_from_map(map_msg.msg.data, info.width, info.height, info.resolution, origin, self.robot.radius)
            self._grid_planner, self._grid_path = (map_msg.msg, GlobalPlanner(grid)), None
        path = self._grid_path
        far = path is None or np.min(np.linalg.norm(path - pose[:2], axis=1)) > self.replan_distance
        if far or self._grid_goal is None or np.any(self._grid_goal != goal_xy):
            try:
                path = self._grid_planner[1].plan(pose[:2], goal_xy)
            except CrowdFMError as e:
                self.rospy.logwarn_throttle(2.0, f"crowdfm ros-node: no grid path on map: {e}")
                return None
            self._grid_path, self._grid_goal = path, goal_xy.copy()
        return path

    # outputs ---------------------------------------------------------------------------------------
    def _publish_plan(self, plan, pose, frame: str, stamp) -> None:
        m = self._m
        waypoints = transform_points(pose, np.asarray(plan.waypoints, np.float64))
        path = m["Path"]()
        path.header.stamp, path.header.frame_id = stamp, frame
        for x, y in waypoints:
            ps = m["PoseStamped"]()
            ps.header = path.header
            ps.pose.position.x, ps.pose.position.y, ps.pose.orientation.w = float(x), float(y), 1.0
            path.poses.append(ps)
        self.pub_traj.publish(path)
        if plan.candidates is None or not len(plan.candidates) or not self.pub_cands.get_num_connections():
            return
        from crowdfm.trajectory import BernsteinBasis, DEFAULT_BASIS

        coeffs = np.asarray(plan.candidates, np.float64)
        basis = DEFAULT_BASIS if coeffs.shape[-1] == DEFAULT_BASIS.num_coeffs else BernsteinBasis(
            order=coeffs.shape[-1] - 1, horizon=DEFAULT_BASIS.horizon, num_samples=DEFAULT_BASIS.num_samples)
        cands = transform_points(pose, basis.positions(coeffs).reshape(-1, 2)).reshape(len(coeffs), -1, 2)
        marker = m["Marker"]()
        marker.header = path.header
        marker.ns, marker.id, marker.type, marker.action = "candidates", 0, m["Marker"].LINE_LIST, m["Marker"].ADD
        marker.scale.x, marker.pose.orientation.w = 0.02, 1.0
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = 0.2, 0.6, 1.0, 0.6
        for c in cands:
            for a, b in zip(c[:-1], c[1:]):
                marker.points.append(m["Point"](x=float(a[0]), y=float(a[1]), z=0.0))
                marker.points.append(m["Point"](x=float(b[0]), y=float(b[1]), z=0.0))
        self.pub_cands.publish(m["MarkerArray"](markers=[marker]))

    def _publish_diagnostics(self, reason: str, v: float, w: float, plan, cycle_ms: float) -> None:
        m = self._m
        safe = bool(plan.safe) if plan is not None else False
        status = m["DiagnosticStatus"](name="crowdfm_node: planner", hardware_id=self.planner_name,
                                       level=m["DiagnosticStatus"].OK if plan is not None and safe
                                       else m["DiagnosticStatus"].WARN, message=reason)
        values = {"reason": reason, "cycle_ms": f"{cycle_ms:.2f}", "safe": str(safe), "v": f"{v:.3f}",
                  "omega": f"{w:.3f}", "planner": self.planner_name}
        if plan is not None and "total" in plan.timings:
            values["plan_ms"] = f"{plan.timings['total']:.2f}"
        status.values = [m["KeyValue"](key=k, value=val) for k, val in values.items()]
        msg = m["DiagnosticArray"](status=[status])
        msg.header.stamp = self.rospy.get_rostime()
        self.pub_diag.publish(msg)


def ros_node(remaps: tyro.conf.Positional[tuple[str, ...]] = ()) -> int:
    """A crowdfm planner as a ROS 1 node (scan, odom, people, goal in; cmd_vel, trajectory, candidates,
    diagnostics out). Settings are ROS parameters (_planner:=orca '_planner_config:=[num_samples=32]' ...);
    ROS remappings (scan:=/front/scan) are passed through.

    Args:
        remaps: ROS command-line arguments: remappings NAME:=NAME and private parameters _NAME:=VALUE.
    """
    rospy = require_rospy()
    rospy.init_node("crowdfm_node", argv=["crowdfm-ros-node", *remaps])
    RosNode(rospy)
    rospy.spin()
    return 0

"""`crowdfm ros-sim`: the project's simulator (`sim.world.World`) as a ROS robot, so that `crowdfm ros-node` can be
driven end to end without Gazebo.

Every period (1 / `~rate` s of wall time) it publishes the world's state at the simulated time, then steps the world
one control step (0.1 s) with the latest `cmd_vel`:

    scan      sensor_msgs/LaserScan   the world's LiDAR (1080 beams, 10 m; no return = inf), frame ~base_frame
    odom      nav_msgs/Odometry       robot pose in ~odom_frame, (v, omega) in ~base_frame; and tf odom -> base
    people    ~people_type            pedsim_msgs/AgentStates (default), people_msgs/People or leg_tracker/PersonArray
    /clock    rosgraph_msgs/Clock     ~start_time + the world's time (for nodes with /use_sim_time true)
    goal      geometry_msgs/PoseStamped   the scenario's goal (latched)
    plan      nav_msgs/Path           the world's global path (latched; again whenever the world re-plans)
    map       nav_msgs/OccupancyGrid  the walls rasterised at 0.1 m (latched)
    ~outcome  std_msgs/String         "running", then the episode's outcome (latched)

It takes `cmd_vel` (geometry_msgs/Twist: linear.x, angular.z) and `~scan_enabled` (std_msgs/Bool: False stops the
scan publisher, to test what the node does with a stale scan). It starts stepping once a node subscribes to scan and
odom and publishes cmd_vel (or after ~wait_for_node s). With ~lockstep (default) it waits, up to ~cmd_timeout s of
wall time, for the node's command for each published state before stepping: an episode through ROS is then the same
closed loop as `crowdfm run`'s (observation, plan, step). Parameters (private): ~scenario (corridor), ~scenario_dir,
~agents (-1: the scenario's), ~seed (0), ~time_limit (0: the world's 150 s), ~rate (10), ~lockstep, ~cmd_timeout
(0.5), ~wait_for_node (30), ~start_time (1.0 s: ROS time 0 means "unset"), ~odom_frame (odom), ~base_frame
(base_link), ~people_type (pedsim), ~exit_on_end (false).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import tyro

from crowdfm.errors import ConfigError
from crowdfm.ros import require_rospy
from crowdfm.ros.convert import quaternion_of


def _param(rospy, name: str, default, kind):
    value = rospy.get_param("~" + name, default)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise ConfigError(f"parameter ~{name} must be {kind.__name__}, got {value!r}")
    return value


class RosSim:
    def __init__(self, rospy):
        from geometry_msgs.msg import PoseStamped, Twist
        from nav_msgs.msg import OccupancyGrid as GridMsg
        from nav_msgs.msg import Odometry, Path
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import LaserScan
        from std_msgs.msg import Bool, String

        from crowdfm.ros.msgs import PEOPLE_TYPES, people_class
        from crowdfm.sim.scenario import load_scenario
        from crowdfm.sim.world import World, WorldConfig

        self.rospy = rospy
        p = lambda name, default, kind: _param(rospy, name, default, kind)  # noqa: E731
        agents = p("agents", -1, int)
        time_limit = p("time_limit", 0.0, float)
        self.seed = p("seed", 0, int)
        self.rate = p("rate", 10.0, float)
        self.lockstep = p("lockstep", True, bool)
        self.cmd_timeout = p("cmd_timeout", 0.5, float)
        self.wait_for_node = p("wait_for_node", 30.0, float)
        self.start_time = p("start_time", 1.0, float)
        self.odom_frame = p("odom_frame", "odom", str)
        self.base_frame = p("base_frame", "base_link", str)
        self.people_type = p("people_type", "pedsim", str)
        self.exit_on_end = p("exit_on_end", False, bool)
        if not self.rate > 0:
            raise ConfigError(f"parameter ~rate must be > 0, got {self.rate!r}")
        if self.people_type not in PEOPLE_TYPES:
            raise ConfigError(f"parameter ~people_type must be one of {', '.join(PEOPLE_TYPES)}, got {self.people_type!r}")
        scenario_dir = p("scenario_dir", "", str) or None
        scenario = load_scenario(p("scenario", "corridor", str), scenario_dir=scenario_dir,
                                 agents=None if agents < 0 else agents, seed=self.seed)
        self.world = World(scenario, WorldConfig() if time_limit <= 0 else WorldConfig(time_limit=time_limit))
        self._lidar_rng = np.random.default_rng(self.seed)

        self._msg = {"Twist": Twist, "LaserScan": LaserScan, "Odometry": Odometry, "Path": Path,
                     "PoseStamped": PoseStamped, "Clock": Clock, "String": String, "GridMsg": GridMsg,
                     "People": people_class(self.people_type)}
        self.pub_scan = rospy.Publisher("scan", LaserScan, queue_size=2)
        self.pub_odom = rospy.Publisher("odom", Odometry, queue_size=2)
        self.pub_people = rospy.Publisher("people", self._msg["People"], queue_size=2)
        self.pub_clock = rospy.Publisher("/clock", Clock, queue_size=2)
        self.pub_goal = rospy.Publisher("goal", PoseStamped, queue_size=1, latch=True)
        self.pub_plan = rospy.Publisher("plan", Path, queue_size=1, latch=True)
        self.pub_map = rospy.Publisher("map", GridMsg, queue_size=1, latch=True)
        self.pub_outcome = rospy.Publisher("~outcome", String, queue_size=1, latch=True)
        try:
            import tf2_ros
            from geometry_msgs.msg import TransformStamped

            self._tf = tf2_ros.TransformBroadcaster()
            self._tf_msg = TransformStamped
        except ImportError:
            self._tf = None
        self._lock = threading.Lock()
        self._cmd = (0.0, 0.0)
        self._cmd_count = 0
        self.scan_enabled = True
        self.sub_cmd = rospy.Subscriber("cmd_vel", Twist, self._on_cmd, queue_size=1)
        self.sub_enable = rospy.Subscriber("~scan_enabled", Bool, self._on_enable, queue_size=1)
        self._published_path = None

    # callbacks -------------------------------------------------------------------------------------
    def _on_cmd(self, msg) -> None:
        v, w = float(msg.linear.x), float(msg.angular.z)
        with self._lock:
            self._cmd = (v, w) if np.isfinite(v) and np.isfinite(w) else (0.0, 0.0)
            self._cmd_count += 1

    def _on_enable(self, msg) -> None:
        self.scan_enabled = bool(msg.data)

    # publishing ------------------------------------------------------------------------------------
    def _stamp(self):
        # whole microseconds, built from integers: Time.from_sec(1.3) is 1.299999999 s, and a node's timer that
        # waits for 1.3 s would miss that tick
        us = int(round((self.start_time + self.world.time) * 1e6))
        return self.rospy.Time(us // 1_000_000, (us % 1_000_000) * 1000)

    def _header(self, msg, frame: str, stamp):
        msg.header.stamp = stamp
        msg.header.frame_id = frame
        return msg

    def _pose_msg(self, pose_msg, x: float, y: float, yaw: float):
        pose_msg.position.x, pose_msg.position.y = float(x), float(y)
        (pose_msg.orientation.x, pose_msg.orientation.y, pose_msg.orientation.z,
         pose_msg.orientation.w) = quaternion_of(yaw)

    def _publish_static(self) -> None:
        from crowdfm.sim.global_path import OccupancyGrid

        world, stamp = self.world, self._stamp()
        goal = self._header(self._msg["PoseStamped"](), self.odom_frame, stamp)
        self._pose_msg(goal.pose, *world.scenario.goal, 0.0)
        self.pub_goal.publish(goal)
        grid = OccupancyGrid.from_walls(world.scenario.walls, world.scenario.bounds,
                                        resolution=world.config.grid_resolution, inflation=0.0)
        m = self._header(self._msg["GridMsg"](), self.odom_frame, stamp)
        m.info.resolution = grid.resolution
        m.info.width, m.info.height = grid.shape
        self._pose_msg(m.info.origin, grid.origin[0], grid.origin[1], 0.0)
        m.data = np.where(grid.distance.T <= 0.0, 100, 0).astype(np.int8).ravel().tolist()
        self.pub_map.publish(m)
        self.pub_outcome.publish(self._msg["String"](data="running"))

    def _publish_path(self, stamp) -> None:
        path = self.world.global_path
        if path is self._published_path:
            return
        self._published_path = path
        from geometry_msgs.msg import PoseStamped

        msg = self._header(self._msg["Path"](), self.odom_frame, stamp)
        for x, y in np.asarray(path, np.float64):
            ps = self._header(PoseStamped(), self.odom_frame, stamp)
            self._pose_msg(ps.pose, x, y, 0.0)
            msg.poses.append(ps)
        self.pub_plan.publish(msg)

    def _publish_state(self) -> None:
        world, stamp = self.world, self._stamp()
        robot, crowd = world.robot, world.crowd
        self._publish_path(stamp)
        if self.scan_enabled:
            lidar = world.lidar
            centres = crowd.positions[crowd.valid]
            ranges = lidar.scan(robot.pose, world.scenario.walls, centres,
                                np.full(len(centres), world.config.ped_body_radius), rng=self._lidar_rng)
            scan = self._header(self._msg["LaserScan"](), self.base_frame, stamp)
            scan.angle_min = float(lidar.angles[0])
            scan.angle_max = float(lidar.angles[-1])
            scan.angle_increment = lidar.step
            scan.scan_time = 1.0 / self.rate
            scan.range_min, scan.range_max = 0.0, float(lidar.config.range)
            scan.ranges = np.where(ranges < lidar.config.range, ranges, np.inf).astype(np.float32).tolist()
            self.pub_scan.publish(scan)
        odom = self._header(self._msg["Odometry"](), self.odom_frame, stamp)
        odom.child_frame_id = self.base_frame
        self._pose_msg(odom.pose.pose, *robot.pose)
        odom.twist.twist.linear.x, odom.twist.twist.angular.z = float(robot.v), float(robot.omega)
        self.pub_odom.publish(odom)
        if self._tf is not None:
            t = self._header(self._tf_msg(), self.odom_frame, stamp)
            t.child_frame_id = self.base_frame
            t.transform.translation.x, t.transform.translation.y = float(robot.pose[0]), float(robot.pose[1])
            q = t.transform.rotation
            q.x, q.y, q.z, q.w = quaternion_of(robot.pose[2])
            self._tf.sendTransform(t)
        self.pub_people.publish(self._people_msg(stamp))
        self.pub_clock.publish(self._msg["Clock"](clock=stamp))

    def _people_msg(self, stamp):
        crowd = self.world.crowd
        msg = self._header(self._msg["People"](), self.odom_frame, stamp)
        items = []
        for i in np.flatnonzero(crowd.valid):
            (x, y), (vx, vy) = crowd.positions[i], crowd.velocities[i]
            items.append((int(crowd.ids[i]), float(x), float(y), float(vx), float(vy)))  # ids outlive rows
        if self.people_type == "pedsim":
            cls = _slot_class(msg, "agent_states")
            for i, x, y, vx, vy in items:
                a = cls()
                self._header(a, self.odom_frame, stamp)
                a.id, a.type, a.social_state = i, 0, "individual_moving"
                self._pose_msg(a.pose, x, y, float(np.arctan2(vy, vx)))
                a.twist.linear.x, a.twist.linear.y = vx, vy
                msg.agent_states.append(a)
        elif self.people_type == "people":
            cls = _slot_class(msg, "people")
            for i, x, y, vx, vy in items:
                msg.people.append(cls(name=str(i), position=_point(x, y), velocity=_point(vx, vy), reliability=1.0))
        else:
            cls = _slot_class(msg, "people")
            for i, x, y, vx, vy in items:
                person = cls(id=i)
                self._pose_msg(person.pose, x, y, 0.0)
                msg.people.append(person)
        return msg

    # the loop --------------------------------------------------------------------------------------
    def _wait_for_node(self) -> None:
        rospy, deadline = self.rospy, time.monotonic() + self.wait_for_node
        while not rospy.is_shutdown() and time.monotonic() < deadline:
            if (self.pub_scan.get_num_connections() and self.pub_odom.get_num_connections()
                    and self.sub_cmd.get_num_connections()):
                time.sleep(0.3)  # the latched goal, plan and map reach the node
                return
            time.sleep(0.05)
        rospy.logwarn("crowdfm ros-sim: no node on scan/odom/cmd_vel after %.0f s; stepping anyway", self.wait_for_node)

    def run(self) -> str | None:
        rospy, world = self.rospy, self.world
        world.reset(self.seed)
        self._publish_static()
        self._publish_state()
        self._wait_for_node()
        period, outcome = 1.0 / self.rate, None
        next_tick = time.monotonic()
        while not rospy.is_shutdown():
            with self._lock:
                count = self._cmd_count
            self._publish_state()
            if self.lockstep:
                deadline = time.monotonic() + self.cmd_timeout
                while time.monotonic() < deadline and not rospy.is_shutdown():
                    with self._lock:
                        if self._cmd_count > count:
                            break
                    time.sleep(0.001)
            next_tick += period
            time.sleep(max(0.0, next_tick - time.monotonic()))
            next_tick = max(next_tick, time.monotonic() - period)
            with self._lock:
                v, w = self._cmd
            _, outcome = world.step(v, w)
            if outcome is not None:
                self._publish_state()
                self.pub_outcome.publish(self._msg["String"](data=outcome))
                rospy.loginfo("crowdfm ros-sim: %s at t = %.1f s", outcome, world.time)
                break
        if not self.exit_on_end:
            rospy.spin()
        else:  # rospy sends on its own threads: let the final state and the outcome reach the subscribers first
            time.sleep(1.0)
        return outcome


def _slot_class(msg, slot: str):
    """The element class of the array field `slot` of a genpy message (dynamic classes live in their module)."""
    import sys

    slot_type = msg._slot_types[msg.__slots__.index(slot)].rstrip("[]")
    pkg, name = slot_type.split("/")
    module = sys.modules[type(msg).__module__]
    return getattr(module, f"_{pkg}__{name}")


def _point(x: float, y: float):
    from geometry_msgs.msg import Point

    return Point(x=x, y=y, z=0.0)


def ros_sim(remaps: tyro.conf.Positional[tuple[str, ...]] = ()) -> int:
    """The simulator as a ROS robot (scan, odom, people, clock; takes cmd_vel). Settings are ROS parameters
    (_scenario:=corridor _agents:=4 _seed:=0 ...); ROS remappings (scan:=/front_scan) are passed through.

    Args:
        remaps: ROS command-line arguments: remappings NAME:=NAME and private parameters _NAME:=VALUE.
    """
    rospy = require_rospy()
    rospy.init_node("crowdfm_sim", argv=["crowdfm-ros-sim", *remaps])
    sim = RosSim(rospy)
    sim.run()
    return 0

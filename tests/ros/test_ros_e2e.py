"""End to end on a real rosmaster (loopback, a free port): `crowdfm ros-sim` drives `crowdfm ros-node` over ROS
topics. Checks: the robot reaches the goal without contact, cmd_vel comes at 10 Hz +- 10%, the episode ends as
`crowdfm run`'s with the same seed and planner, and a stale scan stops the robot. Every process is killed at the end."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from conftest import Processes, requires_ros

pytestmark = [requires_ros, pytest.mark.timeout(180)]  # a hang guard: loaded CI machines start processes slowly

SCENARIO, AGENTS, SEED, PLANNER = "corridor", 4, 1, "orca"


class Recorder:
    """Subscribes (in this process) and keeps what came, with wall arrival times and the latest /clock."""

    def __init__(self):
        import rospy
        from geometry_msgs.msg import Twist
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import LaserScan
        from std_msgs.msg import String

        from crowdfm.ros.msgs import people_arrays, people_class

        self.lock = threading.Lock()
        self.clock = 0.0
        self.cmd, self.odom, self.scan, self.people, self.outcome, self.diag = [], [], [], [], [], []
        self._people_arrays = people_arrays
        from diagnostic_msgs.msg import DiagnosticArray

        self.subs = [
            rospy.Subscriber("/clock", Clock, self._on_clock, queue_size=10),
            rospy.Subscriber("/cmd_vel", Twist, self._on_cmd, queue_size=10),
            rospy.Subscriber("/odom", Odometry, self._on_odom, queue_size=10),
            rospy.Subscriber("/scan", LaserScan, self._on_scan, queue_size=10),
            rospy.Subscriber("/people", people_class("pedsim"), self._on_people, queue_size=10),
            rospy.Subscriber("/crowdfm_sim/outcome", String, self._on_outcome, queue_size=10),
            rospy.Subscriber("/diagnostics", DiagnosticArray, self._on_diag, queue_size=10),
        ]

    def close(self):
        for s in self.subs:
            s.unregister()

    def _on_clock(self, m):
        self.clock = m.clock.to_sec()

    def _on_cmd(self, m):
        with self.lock:
            self.cmd.append((time.monotonic(), self.clock, m.linear.x, m.angular.z))

    def _on_odom(self, m):
        with self.lock:
            self.odom.append((m.header.stamp.to_sec(), m.pose.pose.position.x, m.pose.pose.position.y,
                              m.twist.twist.linear.x))

    def _on_scan(self, m):
        with self.lock:
            self.scan.append(m.header.stamp.to_sec())

    def _on_people(self, m):
        _, xy, _ = self._people_arrays("pedsim", m)
        with self.lock:
            self.people.append((m.header.stamp.to_sec(), xy))

    def _on_outcome(self, m):
        with self.lock:
            self.outcome.append(m.data)

    def _on_diag(self, m):
        with self.lock:
            self.diag.append({kv.key: kv.value for kv in m.status[0].values})

    def wait(self, predicate, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate(self):
                    return
            time.sleep(0.05)
        pytest.fail(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def ros(ros_env):
    import rosgraph
    import rospy

    env, _, log_dir = ros_env
    rosgraph.Master("/crowdfm_test").setParam("/use_sim_time", True)
    if not rospy.core.is_initialized():
        rospy.init_node("crowdfm_test", anonymous=True, disable_signals=True)
    return env, log_dir


def _run(procs, *, planner: str, agents: int, seed: int, exit_on_end: bool = True):
    sim = procs.crowdfm("sim", "ros-sim", f"_scenario:={SCENARIO}", f"_agents:={agents}", f"_seed:={seed}",
                        f"_exit_on_end:={str(exit_on_end).lower()}")
    node = procs.crowdfm("node", "ros-node", f"_planner:={planner}")
    return sim, node


def test_episode_reaches_goal_at_10hz_like_crowdfm_run(ros):
    from crowdfm.eval.runner import simulate_episode
    from crowdfm.planning.base import make_planner
    from crowdfm.sim.scenario import load_scenario
    from crowdfm.sim.world import World

    env, log_dir = ros
    procs = Processes(env, log_dir)
    rec = Recorder()
    try:
        sim, node = _run(procs, planner=PLANNER, agents=AGENTS, seed=SEED)
        rec.wait(lambda r: r.outcome and r.outcome[-1] != "running", 120,
                 f"the episode's outcome\n{procs.log('sim')[-2000:]}\n{procs.log('node')[-2000:]}")
        time.sleep(0.3)
    finally:
        rec.close()
        procs.close()
    outcome = rec.outcome[-1]
    trace = simulate_episode(World(load_scenario(SCENARIO, agents=AGENTS)), make_planner(PLANNER), SEED)
    assert outcome == "success", procs.log("sim")[-2000:]
    assert outcome == trace.outcome
    # no contact: robot to every pedestrian (same stamps) >= 0.5 m, as the world's own outcome says
    odom = {round(t, 3): (x, y) for t, x, y, _ in rec.odom}
    gaps = [np.min(np.linalg.norm(xy - odom[round(t, 3)], axis=1)) for t, xy in rec.people if len(xy) and round(t, 3) in odom]
    assert len(gaps) > 50 and min(gaps) >= 0.5
    end_ros = max(t for t, *_ in rec.odom) - 1.0  # the sim's clock starts at 1 s
    assert abs(end_ros - float(trace.t[-1])) < 0.5  # the same episode: it ends at (about) the same time
    # cmd_vel at 10 Hz +- 10% (wall clock) while the robot drives
    times = np.array([c[0] for c in rec.cmd])
    rate = (len(times) - 1) / (times[-1] - times[0])
    print(f"cmd_vel: {len(times)} messages at {rate:.2f} Hz; ROS episode {end_ros:.1f} s, crowdfm run "
          f"{trace.outcome} at {trace.t[-1]:.1f} s")
    assert 9.0 <= rate <= 11.0


def test_stale_scan_stops_the_robot(ros):
    env, log_dir = ros
    procs = Processes(env, log_dir)
    import rospy
    from std_msgs.msg import Bool

    rec = Recorder()
    enable = rospy.Publisher("/crowdfm_sim/scan_enabled", Bool, queue_size=1, latch=True)
    try:
        _run(procs, planner=PLANNER, agents=0, seed=SEED, exit_on_end=False)
        rec.wait(lambda r: any(v > 0.5 for *_, v in r.odom), 40, f"the robot to move\n{procs.log('node')[-2000:]}")
        enable.publish(Bool(data=False))
        rec.wait(lambda r: r.scan and r.clock > r.scan[-1] + 2.0, 20, "2 s of simulated time without a scan")
        with rec.lock:
            last_scan = rec.scan[-1]
            cmds = [c for c in rec.cmd if c[1] > last_scan]
            odom = [o for o in rec.odom if o[0] > last_scan]
            diag = list(rec.diag)
    finally:
        enable.unregister()
        rec.close()
        procs.close()
    moving = [c for c in cmds if c[2] != 0.0 or c[3] != 0.0]
    stopped_at = max((c[1] for c in moving), default=last_scan)
    # the last non-zero command is within 0.5 s of the last scan (the first cycle after it is zero)
    assert stopped_at - last_scan <= 0.5 + 1e-6, (last_scan, moving[-3:])
    assert all(c[2] == 0.0 and c[3] == 0.0 for c in cmds if c[1] > last_scan + 0.5 + 1e-6)
    assert any(d.get("reason") == "stale scan" for d in diag)
    assert odom[-1][3] == pytest.approx(0.0, abs=1e-9)  # and the robot has come to rest

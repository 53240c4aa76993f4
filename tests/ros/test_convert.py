"""crowdfm.ros.convert against the simulator's own World.observe() for the same scene (no ROS needed), and the
shipped message definitions against their pinned MD5 sums (needs genpy)."""

import numpy as np
import pytest

from conftest import requires_ros
from crowdfm.ros.convert import build_observation, compose, grid_from_map, quaternion_of, scan_points, yaw_of
from crowdfm.sim.scenario import load_scenario
from crowdfm.sim.world import World


def _ros_view(world):
    """What ros-sim publishes for the world's current state: float32 ranges with inf for no return, the pose,
    (v, omega), people in the world frame and the world's global path."""
    robot, crowd, lidar = world.robot, world.crowd, world.lidar
    centres = crowd.positions[crowd.valid]
    ranges = lidar.scan(robot.pose, world.scenario.walls, centres, np.full(len(centres), world.config.ped_body_radius))
    ranges = np.where(ranges < lidar.config.range, ranges, np.inf).astype(np.float32)
    return dict(ranges=ranges, angle_min=np.float32(lidar.angles[0]), angle_increment=np.float32(lidar.step),
                range_max=np.float32(lidar.config.range))


@pytest.mark.parametrize("scenario,steps", [("corridor", 12), ("plaza", 8)])
def test_observation_matches_world_observe(scenario, steps):
    """The same scene through ROS's message fields and through World.observe(): the LiDAR points agree within
    float32 precision; fed the world's own points, the Observation is World.observe()'s exactly (points, tracks,
    heading, subgoal, goal, velocity, acceleration); through float32 ranges and angles, a point that lies on a
    voxel edge (beams along the ego axes) may fall into the neighbouring voxel, so the downsampled points agree
    within one voxel diagonal and in number."""
    world = World(load_scenario(scenario))
    obs = world.reset(seed=3)
    for k in range(steps + 1):
        view = _ros_view(world)
        pts = scan_points(view["ranges"], float(view["angle_min"]), float(view["angle_increment"]), 0.0,
                          float(view["range_max"]))
        robot, crowd = world.robot, world.crowd
        exact_ranges = world.lidar.scan(robot.pose, world.scenario.walls, crowd.positions[crowd.valid],
                                        np.full(int(crowd.valid.sum()), world.config.ped_body_radius))
        exact_pts = world.lidar.points(exact_ranges)
        np.testing.assert_allclose(pts, exact_pts, atol=1e-5)
        args = (crowd.positions[crowd.valid], crowd.velocities[crowd.valid], world.global_path, world.scenario.goal)
        exact = build_observation(robot.pose, robot.v, robot.omega, robot.accel, exact_pts, *args)
        for name in ("points", "points_mask", "peds", "peds_mask", "heading", "subgoal", "goal", "velocity",
                     "acceleration"):
            np.testing.assert_allclose(getattr(exact, name), getattr(obs, name), atol=1e-6, err_msg=name)
        ours = build_observation(robot.pose, robot.v, robot.omega, robot.accel, pts, *args)
        assert abs(int(ours.points_mask.sum()) - int(obs.points_mask.sum())) <= 2
        a, b = ours.points[ours.points_mask], obs.points[obs.points_mask]
        nearest = np.linalg.norm(a[:, None] - b[None], axis=2).min(axis=1)
        assert nearest.max() <= 0.16 * np.sqrt(2) and np.mean(nearest < 1e-4) > 0.9
        np.testing.assert_array_equal(ours.peds_mask, obs.peds_mask)
        np.testing.assert_allclose(ours.peds, obs.peds, atol=1e-6)
        assert obs.points_mask.sum() > 20 and (k == 0 or obs.peds_mask.any())
        obs, outcome = world.step(0.6, 0.2 * np.sin(k))
        assert outcome is None


def test_scan_points_mounting_and_invalid_ranges():
    ranges = [1.0, np.inf, np.nan, 0.05, 10.0, 2.0]
    pts = scan_points(ranges, 0.0, np.pi / 2, 0.1, 10.0, laser_pose=(0.5, 0.0, np.pi))
    # beams 0 (1 m at 0 rad) and 5 (2 m at 5 pi/2 = pi/2) are returns; the laser looks backwards from x = 0.5
    np.testing.assert_allclose(pts, [[-0.5, 0.0], [0.5, -2.0]], atol=1e-12)


def test_pose_helpers():
    for yaw in (-3.0, -0.4, 0.0, 1.2, 3.1):
        assert yaw_of(*quaternion_of(yaw)) == pytest.approx(yaw)
    np.testing.assert_allclose(compose([1.0, 2.0, np.pi / 2], [1.0, 0.0, 0.1]), [1.0, 3.0, np.pi / 2 + 0.1])


def test_grid_from_map_plans_around_a_wall():
    from crowdfm.sim.global_path import GlobalPlanner

    width, height, res = 60, 40, 0.1  # 6 m x 4 m, a wall at x = 3 m from y = 0 to 3 m
    cells = np.zeros((height, width), np.int8)
    cells[:30, 30] = 100
    grid = grid_from_map(cells.ravel(), width, height, res, (0.0, 0.0, 0.0), inflation=0.3)
    path = GlobalPlanner(grid).plan([1.0, 1.0], [5.0, 1.0])
    assert path[:, 1].max() > 3.0  # around the wall's free end


PINNED_MD5 = {
    "pedsim_msgs/AgentStates": "aa81ea94344df8d81e135b65d4d499b1",
    "people_msgs/People": "18722f4b8db20cc2369740732357847b",
    "leg_tracker/PersonArray": "7b54bf6148ab21083b85a27eec643002",
    "pedsim_msgs/AgentState": "b47b93bd58ccba0e6f058fd6a71a4915",
    "people_msgs/Person": "0b7c0818b76476f3863bd13f4d59f8df",
    "leg_tracker/Person": "4f334171b5664340c323a1982b554a22",
    "pedsim_msgs/AgentForce": "dcd8d82cea8453731000bbf59474a5b8",
}
"""the three top-level sums are those in each package's generated code (C++/Lisp/JS headers)"""


@requires_ros
@pytest.mark.parametrize("msg_type", sorted(PINNED_MD5))
def test_shipped_message_md5(msg_type):
    from crowdfm.ros.msgs import MD5SUMS, message_class

    assert MD5SUMS[msg_type] == PINNED_MD5[msg_type]
    assert message_class(msg_type)._md5sum == PINNED_MD5[msg_type]


@requires_ros
def test_people_messages_round_trip():
    """Each people type serialises and deserialises, and people_arrays reads positions and velocities."""
    from io import BytesIO

    from geometry_msgs.msg import Point

    from crowdfm.ros.msgs import people_arrays, people_class
    from crowdfm.ros.sim import _slot_class

    for kind, slot in (("pedsim", "agent_states"), ("people", "people"), ("leg_tracker", "people")):
        cls = people_class(kind)
        msg = cls()
        item = _slot_class(msg, slot)()
        if kind == "pedsim":
            item.id, item.pose.position.x, item.pose.position.y, item.twist.linear.x = 7, 1.0, 2.0, 0.5
        elif kind == "people":
            item.position, item.velocity = Point(x=1.0, y=2.0), Point(x=0.5, y=0.0)
        else:
            item.id, item.pose.position.x, item.pose.position.y = 7, 1.0, 2.0
        getattr(msg, slot).append(item)
        buf = BytesIO()
        msg.serialize(buf)
        back = cls().deserialize(buf.getvalue())
        ids, xy, vel = people_arrays(kind, back)
        np.testing.assert_allclose(xy, [[1.0, 2.0]])
        if kind == "leg_tracker":
            assert vel is None
        else:
            np.testing.assert_allclose(vel, [[0.5, 0.0]])


def test_ros_is_optional():
    """The package imports and the conversion runs without rospy; the node says how to get it."""
    import crowdfm.ros
    import crowdfm.ros.convert  # noqa: F401

    try:
        import rospy  # noqa: F401
    except ImportError:
        from crowdfm.errors import CrowdFMError

        with pytest.raises(CrowdFMError, match="crowdfm ros-setup"):
            crowdfm.ros.require_rospy()


@requires_ros
def test_ros_does_not_shadow_the_environment():
    """Debian's dist-packages come after this environment's packages: numpy and torch are the environment's."""
    import sys

    import numpy
    import rospy
    import torch

    debian = "/usr/lib/python3/dist-packages"
    assert rospy.__file__.startswith(debian) or debian not in sys.path
    assert not numpy.__file__.startswith(debian) and not torch.__file__.startswith(debian)
    if debian in sys.path:
        assert all(sys.path.index(debian) > i for i, p in enumerate(sys.path) if p.endswith("site-packages")
                   and p != debian and p in sys.path[: sys.path.index(debian)])


def test_shipped_launch_and_rviz_files():
    import xml.etree.ElementTree as ET
    from importlib import resources

    root = resources.files("crowdfm.ros")
    launch = ET.fromstring((root / "launch" / "crowdfm_sim.launch").read_text())
    assert {n.get("type") for n in launch.iter("node")} >= {"ros_sim", "ros_node"}
    for n in ("ros_sim", "ros_node"):
        assert (root / "scripts" / n).is_file()
    assert ET.fromstring((root / "package.xml").read_text()).findtext("name") == "crowdfm_ros"
    text = (root / "rviz" / "crowdfm.rviz").read_text()
    assert "/crowdfm_node/trajectory" in text and "/crowdfm_node/candidates" in text

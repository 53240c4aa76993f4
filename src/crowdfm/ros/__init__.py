"""ROS 1 integration: `crowdfm ros-node` (a planner on a robot) and `crowdfm ros-sim` (the simulator as a robot).

ROS is optional: nothing in crowdfm imports this package, and `convert` and `setup` need no ROS. Debian 12's ROS 1
packages are for /usr/bin/python3; `crowdfm ros-setup` makes a virtual environment see them (`crowdfm.ros.setup`).
"""

from __future__ import annotations

from crowdfm.errors import CrowdFMError

DEBIAN_PACKAGES = ("ros-core", "python3-rospy", "python3-rosmaster", "python3-sensor-msgs", "python3-geometry-msgs",
                   "python3-nav-msgs", "python3-visualization-msgs", "python3-std-msgs", "python3-diagnostic-msgs",
                   "python3-rosgraph-msgs", "python3-genpy", "python3-roslaunch", "python3-tf2-ros")
"""what `apt-get install --no-install-recommends` needs for the node, the simulator and the tests"""


def require_rospy():
    """rospy, or CrowdFMError saying how to get it."""
    try:
        import rospy
    except ImportError:
        raise CrowdFMError("rospy is not importable: apt-get install " + " ".join(DEBIAN_PACKAGES)
                           + ", then run `crowdfm ros-setup` in this environment") from None
    return rospy

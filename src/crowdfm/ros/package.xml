<?xml version="1.0"?>
<!-- Makes crowdfm/ros a ROS package (crowdfm_ros) for roslaunch: export ROS_PACKAGE_PATH=$(python -c
     "import crowdfm.ros, os; print(os.path.dirname(crowdfm.ros.__file__))"):$ROS_PACKAGE_PATH -->
<package format="2">
  <name>crowdfm_ros</name>
  <version>0.1.0</version>
  <description>crowdfm planners as a ROS 1 node, and the crowdfm simulator as a ROS robot</description>
  <maintainer email="crowdfm@example.invalid">crowdfm</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
</package>

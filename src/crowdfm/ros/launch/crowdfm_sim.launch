<?xml version="1.0"?>
<!-- crowdfm ros-sim (the simulator as a robot) and crowdfm ros-node (the planner), on simulated time.
     roslaunch crowdfm_ros crowdfm_sim.launch planner:=crowdfm scenario:=plaza agents:=10 rviz:=true
     (needs ROS_PACKAGE_PATH to hold the crowdfm/ros folder, and the environment's python3 on PATH) -->
<launch>
  <arg name="planner" default="crowdfm"/>
  <arg name="planner_config" default="[]"/>
  <arg name="scenario" default="corridor"/>
  <arg name="agents" default="-1"/>
  <arg name="seed" default="0"/>
  <arg name="people_type" default="pedsim"/>
  <arg name="rviz" default="false"/>

  <param name="/use_sim_time" value="true"/>

  <node pkg="crowdfm_ros" type="ros_sim" name="crowdfm_sim" output="screen" required="true">
    <param name="scenario" value="$(arg scenario)"/>
    <param name="agents" value="$(arg agents)"/>
    <param name="seed" value="$(arg seed)"/>
    <param name="people_type" value="$(arg people_type)"/>
  </node>

  <node pkg="crowdfm_ros" type="ros_node" name="crowdfm_node" output="screen">
    <param name="planner" value="$(arg planner)"/>
    <rosparam param="planner_config" subst_value="true">$(arg planner_config)</rosparam>
    <param name="people_type" value="$(arg people_type)"/>
  </node>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find crowdfm_ros)/rviz/crowdfm.rviz"/>
</launch>

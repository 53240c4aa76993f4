<?xml version="1.0" encoding="UTF-8"?>
<!-- atrium: a 16 m x 16 m atrium written for crowdfm (BSD-3-Clause, pedsim_ros's scenario format), with no robot
     agent and no robot_start / robot_goal waypoints, as many pedsim_ros worlds made for crowds alone: crowdfm run
     picks the robot's start and goal far apart on the map from the seed (as with "start auto, goal auto").
     Four pillars; fourteen people walk between the corners and the middle in four clusters. -->
<scenario>
    <obstacle x1="0" y1="0" x2="16" y2="0"/>
    <obstacle x1="16" y1="0" x2="16" y2="16"/>
    <obstacle x1="16" y1="16" x2="0" y2="16"/>
    <obstacle x1="0" y1="16" x2="0" y2="0"/>
    <!--pillars, 1 m square-->
    <obstacle x1="4.5" y1="4.5" x2="5.5" y2="4.5"/>
    <obstacle x1="5.5" y1="4.5" x2="5.5" y2="5.5"/>
    <obstacle x1="5.5" y1="5.5" x2="4.5" y2="5.5"/>
    <obstacle x1="4.5" y1="5.5" x2="4.5" y2="4.5"/>
    <obstacle x1="10.5" y1="4.5" x2="11.5" y2="4.5"/>
    <obstacle x1="11.5" y1="4.5" x2="11.5" y2="5.5"/>
    <obstacle x1="11.5" y1="5.5" x2="10.5" y2="5.5"/>
    <obstacle x1="10.5" y1="5.5" x2="10.5" y2="4.5"/>
    <obstacle x1="4.5" y1="10.5" x2="5.5" y2="10.5"/>
    <obstacle x1="5.5" y1="10.5" x2="5.5" y2="11.5"/>
    <obstacle x1="5.5" y1="11.5" x2="4.5" y2="11.5"/>
    <obstacle x1="4.5" y1="11.5" x2="4.5" y2="10.5"/>
    <obstacle x1="10.5" y1="10.5" x2="11.5" y2="10.5"/>
    <obstacle x1="11.5" y1="10.5" x2="11.5" y2="11.5"/>
    <obstacle x1="11.5" y1="11.5" x2="10.5" y2="11.5"/>
    <obstacle x1="10.5" y1="11.5" x2="10.5" y2="10.5"/>

    <waypoint id="sw" x="2" y="2" r="1.5"/>
    <waypoint id="se" x="14" y="2" r="1.5"/>
    <waypoint id="ne" x="14" y="14" r="1.5"/>
    <waypoint id="nw" x="2" y="14" r="1.5"/>
    <waypoint id="middle" x="8" y="8" r="1.5"/>

    <agent x="3" y="8" n="4" dx="2" dy="4" type="0">
        <addwaypoint id="ne"/>
        <addwaypoint id="middle"/>
        <addwaypoint id="sw"/>
    </agent>
    <agent x="13" y="8" n="4" dx="2" dy="4" type="0">
        <addwaypoint id="nw"/>
        <addwaypoint id="middle"/>
        <addwaypoint id="se"/>
    </agent>
    <agent x="8" y="3" n="3" dx="4" dy="2" type="0">
        <addwaypoint id="ne"/>
        <addwaypoint id="nw"/>
    </agent>
    <agent x="8" y="13" n="3" dx="4" dy="2" type="1">
        <addwaypoint id="sw"/>
        <addwaypoint id="se"/>
    </agent>
</scenario>

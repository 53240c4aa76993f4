<?xml version="1.0" encoding="UTF-8"?>
<!-- corridor: a 12 m x 3 m corridor written for crowdfm (BSD-3-Clause, same format as PEDSIM's scenarios).
     Ten pedestrians walk its length in both directions; the robot goes from the west end to the east end. -->
<scenario>
    <obstacle x1="0" y1="0" x2="12" y2="0"/>
    <obstacle x1="12" y1="0" x2="12" y2="3"/>
    <obstacle x1="12" y1="3" x2="0" y2="3"/>
    <obstacle x1="0" y1="3" x2="0" y2="0"/>

    <waypoint id="west_end" x="2" y="1.5" r="1"/>
    <waypoint id="east_end" x="10" y="1.5" r="1"/>
    <waypoint id="robot_start" x="1" y="1.5" r="0.5"/>
    <waypoint id="robot_goal" x="11" y="1.5" r="0.5"/>

    <agent x="4" y="1.5" n="5" dx="2" dy="1.5" type="0">
        <addwaypoint id="east_end"/>
        <addwaypoint id="west_end"/>
    </agent>
    <agent x="8" y="1.5" n="5" dx="2" dy="1.5" type="0">
        <addwaypoint id="west_end"/>
        <addwaypoint id="east_end"/>
    </agent>
</scenario>

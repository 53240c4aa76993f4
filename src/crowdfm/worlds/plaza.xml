<?xml version="1.0" encoding="UTF-8"?>
<!-- plaza: a 20 m x 20 m hall written for crowdfm (BSD-3-Clause, same format as PEDSIM's scenarios).
     Four pillars, a kiosk with a waiting queue (the line grows south of it), doors north and south, 30 pedestrians in five clusters;
     two streams cross the robot's west-to-east route, two walk the diagonals. -->
<scenario>
    <!--outer walls-->
    <obstacle x1="0" y1="0" x2="20" y2="0"/>
    <obstacle x1="20" y1="0" x2="20" y2="20"/>
    <obstacle x1="20" y1="20" x2="0" y2="20"/>
    <obstacle x1="0" y1="20" x2="0" y2="0"/>
    <!--pillars, 1 m square, off the pedestrians' straight lines-->
    <obstacle x1="6" y1="10" x2="7" y2="10"/>
    <obstacle x1="7" y1="10" x2="7" y2="11"/>
    <obstacle x1="7" y1="11" x2="6" y2="11"/>
    <obstacle x1="6" y1="11" x2="6" y2="10"/>
    <obstacle x1="13" y1="9" x2="14" y2="9"/>
    <obstacle x1="14" y1="9" x2="14" y2="10"/>
    <obstacle x1="14" y1="10" x2="13" y2="10"/>
    <obstacle x1="13" y1="10" x2="13" y2="9"/>
    <obstacle x1="3" y1="14" x2="4" y2="14"/>
    <obstacle x1="4" y1="14" x2="4" y2="15"/>
    <obstacle x1="4" y1="15" x2="3" y2="15"/>
    <obstacle x1="3" y1="15" x2="3" y2="14"/>
    <obstacle x1="16" y1="5" x2="17" y2="5"/>
    <obstacle x1="17" y1="5" x2="17" y2="6"/>
    <obstacle x1="17" y1="6" x2="16" y2="6"/>
    <obstacle x1="16" y1="6" x2="16" y2="5"/>
    <!--kiosk counter by the north wall-->
    <obstacle x1="6" y1="17" x2="8" y2="17"/>
    <obstacle x1="8" y1="17" x2="8" y2="17.5"/>
    <obstacle x1="8" y1="17.5" x2="6" y2="17.5"/>
    <obstacle x1="6" y1="17.5" x2="6" y2="17"/>

    <!--waypoints-->
    <waypoint id="north_door" x="10" y="18.5" r="1.5"/>
    <waypoint id="south_door" x="10" y="1.5" r="1.5"/>
    <waypoint id="north_west" x="2" y="18" r="1.5"/>
    <waypoint id="south_east" x="18" y="2" r="1.5"/>
    <waypoint id="north_east" x="18" y="18" r="1.5"/>
    <waypoint id="south_west" x="2" y="2" r="1.5"/>
    <queue id="kiosk" x="7" y="16.3" direction="90"/>

    <waypoint id="robot_start" x="1.5" y="10" r="1"/>
    <waypoint id="robot_goal" x="18.5" y="10" r="1"/>

    <!--the robot-->
    <agent x="1.5" y="10" n="1" dx="0" dy="0" type="2">
        <addwaypoint id="robot_start"/>
        <addwaypoint id="robot_goal"/>
    </agent>

    <!--pedestrians-->
    <agent x="10" y="3" n="8" dx="3" dy="2" type="0">
        <addwaypoint id="north_door"/>
        <addwaypoint id="south_door"/>
    </agent>
    <agent x="10" y="17" n="8" dx="3" dy="2" type="0">
        <addwaypoint id="south_door"/>
        <addwaypoint id="north_door"/>
    </agent>
    <agent x="3" y="17" n="6" dx="2" dy="2" type="0">
        <addwaypoint id="south_east"/>
        <addwaypoint id="north_west"/>
    </agent>
    <agent x="17" y="17" n="5" dx="2" dy="2" type="1">
        <addwaypoint id="south_west"/>
        <addwaypoint id="north_east"/>
    </agent>
    <agent x="9" y="14" n="3" dx="2" dy="1" type="0">
        <addqueue id="kiosk"/>
        <addwaypoint id="south_west"/>
        <addwaypoint id="north_east"/>
    </agent>
</scenario>

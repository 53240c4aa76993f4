<?xml version="1.0" encoding="UTF-8"?>
<!-- arcade: a 24 m x 12 m shopping arcade written for crowdfm (BSD-3-Clause, pedsim_ros's scenario format).
     Two shops along the north wall (attractions: passers-by stop to shop in them for a while), two pillars,
     and two streams of passers-by: a source by the west door adds 2 people every 5 s who walk east and leave
     through the east door (a sink), and one by the east door adds 2 who leave through the west door. Eight
     strollers loop through the arcade. The robot crosses it from west to east. -->
<scenario>
    <!--outer walls-->
    <obstacle x1="0" y1="0" x2="24" y2="0"/>
    <obstacle x1="24" y1="0" x2="24" y2="12"/>
    <obstacle x1="24" y1="12" x2="0" y2="12"/>
    <obstacle x1="0" y1="12" x2="0" y2="0"/>
    <!--shop fronts: low partitions between the two shops and beside them-->
    <obstacle x1="3" y1="12" x2="3" y2="10.5"/>
    <obstacle x1="11" y1="12" x2="11" y2="10.5"/>
    <obstacle x1="13" y1="12" x2="13" y2="10.5"/>
    <obstacle x1="21" y1="12" x2="21" y2="10.5"/>
    <!--pillars, 0.6 m square-->
    <obstacle x1="8" y1="5.7" x2="8.6" y2="5.7"/>
    <obstacle x1="8.6" y1="5.7" x2="8.6" y2="6.3"/>
    <obstacle x1="8.6" y1="6.3" x2="8" y2="6.3"/>
    <obstacle x1="8" y1="6.3" x2="8" y2="5.7"/>
    <obstacle x1="15.4" y1="5.7" x2="16" y2="5.7"/>
    <obstacle x1="16" y1="5.7" x2="16" y2="6.3"/>
    <obstacle x1="16" y1="6.3" x2="15.4" y2="6.3"/>
    <obstacle x1="15.4" y1="6.3" x2="15.4" y2="5.7"/>

    <!--doors: where the streams enter (b=1, source) and leave (b=2, sink: removed within r)-->
    <waypoint id="west_in" x="2" y="8.5" r="1" b="1"/>
    <waypoint id="east_in" x="22" y="3.5" r="1" b="1"/>
    <waypoint id="east_out" x="23" y="8.5" r="0.8" b="2"/>
    <waypoint id="west_out" x="1" y="3.5" r="0.8" b="2"/>
    <!--the arcade's middle and the strollers' loop-->
    <waypoint id="mid_north" x="12" y="8.5" r="1.5"/>
    <waypoint id="mid_south" x="12" y="3.5" r="1.5"/>
    <waypoint id="loop_nw" x="5" y="8" r="1.5"/>
    <waypoint id="loop_ne" x="19" y="8" r="1.5"/>
    <waypoint id="loop_se" x="19" y="3" r="1.5"/>
    <waypoint id="loop_sw" x="5" y="3" r="1.5"/>
    <waypoint id="robot_start" x="1.2" y="6" r="0.5"/>
    <waypoint id="robot_goal" x="22.8" y="6" r="0.5"/>

    <!--shops: strength 2 attracts about one passer-by in two within 3 m of a shop over 30 s-->
    <attraction id="bookshop" x="7" y="10.5" width="6" height="2" strength="2"/>
    <attraction id="cafe" x="17" y="10.5" width="6" height="2" strength="2"/>

    <agent x="1.2" y="6" n="1" dx="0" dy="0" type="2">
        <addwaypoint id="robot_start"/>
        <addwaypoint id="robot_goal"/>
    </agent>
    <source x="2.5" y="8.5" n="2" dx="2" dy="2" type="0">
        <addwaypoint id="mid_north"/>
        <addwaypoint id="east_out"/>
    </source>
    <source x="21.5" y="3.5" n="2" dx="2" dy="2" type="0">
        <addwaypoint id="mid_south"/>
        <addwaypoint id="west_out"/>
    </source>
    <agent x="12" y="6" n="8" dx="8" dy="4" type="0">
        <addwaypoint id="loop_ne"/>
        <addwaypoint id="loop_se"/>
        <addwaypoint id="loop_sw"/>
        <addwaypoint id="loop_nw"/>
    </agent>
</scenario>

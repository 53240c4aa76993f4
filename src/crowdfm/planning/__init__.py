"""Planners: the common protocol, PRIEST projection and CEM, costs, the controller, the baselines."""

from crowdfm.planning.base import Plan, Planner, available_planners, make_planner, register_planner

__all__ = ["Plan", "Planner", "available_planners", "make_planner", "register_planner"]

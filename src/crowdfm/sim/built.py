"""What the worlds built in code (`crowdfm.sim.barn`, `crowdfm.sim.procedural`) share: the pedestrian-count check
and the `Scenario` of walls and a crowd, with no queues, bounds from the walls, start and goal checked."""

from __future__ import annotations

import numpy as np

from crowdfm.errors import ScenarioError
from crowdfm.sim.scenario import AgentCluster, Scenario, Waypoint, compute_bounds, finish_scenario


def check_agents(agents) -> None:
    """A built world's pedestrian count must be a non-negative integer (ScenarioError naming the value)."""
    if isinstance(agents, bool) or not isinstance(agents, (int, np.integer)) or agents < 0:
        raise ScenarioError(f"agents must be a non-negative integer, got {agents!r}")


def built_scenario(name: str, walls: np.ndarray, waypoints: dict[str, Waypoint], clusters: list[AgentCluster],
                   source: str, start, goal) -> Scenario:
    """The scenario of walls (W, 4) and a crowd (waypoints, agent clusters), start and goal (x, y) filled in
    and validated by `finish_scenario`."""
    scenario = Scenario(name=name, walls=walls, waypoints=waypoints, queues={}, agents=clusters, start=None,
                        goal=None, bounds=compute_bounds(walls, []), source=source)
    return finish_scenario(scenario, start=start, goal=goal)

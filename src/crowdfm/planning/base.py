"""The planner protocol that every planner (Crowd-FM and every baseline) implements, and the registry.

    planner = make_planner("dwa")         # by name
    planner.reset()                       # at the start of an episode
    plan = planner.plan(observation)      # one cycle, ego frame

A planner returns a ``Plan``: the chosen trajectory as Bernstein coefficients (ego frame) and its waypoints,
optionally the candidate set with their costs, a `safe` flag (False when no candidate was collision-free: the
controller then brakes), optionally a direct command (v, omega) for planners that choose velocities (DWA,
ORCA, SFM, DRL-VO: the controller then applies it), and per-stage timings in milliseconds.

Two optional parts of the protocol, for planners that need them (DRL-VO):
- `sense(sensors: crowdfm.sensors.RawSensors)`: the raw sensor frame (the full LiDAR scan, every tracked person,
  the global path), which the closed-loop runner passes before each `plan` call;
- a float class attribute `control_dt`: the planner's own control period in seconds (the runner steps the world
  at that period instead of WorldConfig's 0.1 s).
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass, field
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from crowdfm.errors import ConfigError
from crowdfm.observation import Observation


@dataclass
class Plan:
    coeffs: np.ndarray
    """(2, n+1) chosen trajectory's Bernstein coefficients, ego frame"""
    waypoints: np.ndarray
    """(N, 2) chosen trajectory sampled over the horizon, ego frame"""
    safe: bool = True
    """False when no candidate was collision-free: the controller brakes instead of tracking `coeffs`"""
    candidates: np.ndarray | None = None
    """(K, 2, n+1) the candidate set, if the planner has one"""
    costs: np.ndarray | None = None
    """(K,) a per-candidate cost (lower is better) or negated score"""
    chosen: int | None = None
    """index of the chosen candidate in `candidates`"""
    command: tuple[float, float] | None = None
    """(v, omega) for planners that choose a velocity directly; the controller then applies it"""
    timings: dict[str, float] = field(default_factory=dict)
    """per-stage wall time in milliseconds, e.g. {"flow": 11.2, "projection": 4.1, "total": 16.0}"""
    evasive: bool = False
    """True when the plan is a deliberate evasive choice made because no candidate was collision-free (the planner
    compared it with stopping): the controller follows it even when `safe` is False"""
    info: dict = field(default_factory=dict)


@runtime_checkable
class Planner(Protocol):
    name: str

    def reset(self) -> None: ...

    def plan(self, observation: Observation) -> Plan: ...


_REGISTRY: dict[str, Callable[..., Planner]] = {}
# Planners defined in modules that are imported on first use (keeps `import crowdfm` light: no torch).
_LAZY: dict[str, str] = {
    "goal": "crowdfm.planning.baselines.goal",
    "dwa": "crowdfm.planning.baselines.dwa",
    "sfm": "crowdfm.planning.baselines.sfm",
    "orca": "crowdfm.planning.baselines.orca",
    "cohan": "crowdfm.planning.baselines.cohan",
    "cem": "crowdfm.planning.cem",
    "cfm": "crowdfm.planning.crowdfm_planner",
    "cfm-noguide": "crowdfm.planning.crowdfm_planner",
    "crowdfm": "crowdfm.planning.crowdfm_planner",
    "crowdfm-scorer": "crowdfm.planning.crowdfm_planner",
    "crowdfm-fast": "crowdfm.planning.crowdfm_planner",
    "crowdsurfer": "crowdfm.planning.crowdsurfer_planner",
    "drl-vo": "crowdfm.planning.drl_vo",
}


def register_planner(name: str):
    """Class/function decorator: `@register_planner("dwa")` makes `make_planner("dwa", **kw)` build it."""

    def deco(factory):
        _REGISTRY[name] = factory
        return factory

    return deco


def available_planners() -> list[str]:
    names = set(_REGISTRY)
    for name, module in _LAZY.items():
        if importlib.util.find_spec(module) is not None:
            names.add(name)
    return sorted(names)


def planner_factory(name: str) -> Callable[..., Planner]:
    """The class or function that `make_planner(name, ...)` calls (its signature says which keywords it takes)."""
    if name not in _REGISTRY and name in _LAZY and importlib.util.find_spec(_LAZY[name]) is not None:
        importlib.import_module(_LAZY[name])
    if name not in _REGISTRY:
        raise ConfigError(f"unknown planner {name!r}; known planners: {', '.join(available_planners())}")
    return _REGISTRY[name]


def make_planner(name: str, **kwargs) -> Planner:
    """Build a registered planner by name; unknown names raise ConfigError listing the known ones."""
    return planner_factory(name)(**kwargs)


def planners_command() -> None:
    """List the registered planners."""
    for name in available_planners():
        print(name)

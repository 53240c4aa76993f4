"""DRL-VO's training environment on our simulator: `DrlVoEnv`, a gymnasium env beside `crowdfm.sim.env.CrowdNavEnv`.

    env = DrlVoEnv(scenario="lobby_35", agents=34)
    x, info = env.reset(seed=0)                 # x: (19202,) float32, crowdfm.planning.drl_vo_inputs
    x, r, terminated, truncated, info = env.step([0.2, -0.1])     # the action in [-1, 1]^2

As DRL-VO trains (`drl_nav_env.py`): the lobby with 34 pedestrians; each episode a start drawn across the hall
and a goal 4.2-7 m from it (straight line; both on free space reachable from the scenario's own start, 0.5 m
from walls; DRL-VO draws from 19 fixed start poses of its Gazebo map, which our map frame does not share); 20 Hz
steps (the world's control_dt 0.05 s, 2 simulation steps), the raw scan at that rate; the goal reached at 0.3 m;
512 steps at most. The action maps to (v, omega) as the planner's (`action_to_command`: [0, 0.5] m/s,
[-2, 2] rad/s), becomes the planner's Plan and goes through the same `Controller` (clipped to the robot's
limits, braked when the commanded arc is unsafe), so that training and `crowdfm run --planner drl-vo` drive the
robot the same way. The inference rules (stop near the subgoal, turn when something is within 0.4 m) are not
applied in training, as in DRL-VO.

The episode ends (terminated) at the goal, at a contact (the world's rule, which is DRL-VO's bump: a scan reading
within 0.3 m; so its "3 bumps" become the first), after 3 bumps by the scan rule (the counter reset every episode),
or at the 512-step limit, which DRL-VO treats as a failure with -20 and so as terminal, not truncated.
`info`: "outcome" (None while running; "success", "collision_pedestrian", "collision_wall", "collision_bump" (3
scan bumps without a contact) or "timeout"),
"reward_terms" (goal, collision, rotation, vo), "steps".

Headings for the VO term are drawn from the env's own generator (gymnasium's `np_random`, seeded by `reset`).
Vectorised over processes with stable-baselines3's SubprocVecEnv or gymnasium's AsyncVectorEnv.
"""

from __future__ import annotations

from dataclasses import replace
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy import ndimage

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.planning.baselines.common import arc_poses, velocity_plan
from crowdfm.planning.controller import Controller
from crowdfm.planning.drl_vo import CONTROL_DT, action_to_command
from crowdfm.planning.drl_vo_inputs import OBS_SIZE, DrlVoInputs
from crowdfm.robot import RobotSpec
from crowdfm.sim.scenario import Scenario, load_scenario
from crowdfm.sim.world import World, WorldConfig
from crowdfm.train import drl_vo_reward as rw
from crowdfm.trajectory import DEFAULT_BASIS

ENV_ID = "crowdfm/DrlVo-v0"
START_CLEARANCE = 0.5
"""starts and goals keep this far from walls, m"""
SPAWN_CLEARANCE = 1.0
"""a start with a pedestrian nearer than this after the crowd spawned is drawn again, m"""
MAX_BUMPS = 3
OBS_BOUND = 1e3
"""the observation space's bound (the maps lie in [-1, 1]; the scaled subgoal is larger off the path)"""


class DrlVoEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, scenario: str | Scenario = "lobby_35", agents: int | None = 34, scenario_dir: str | None = None,
                 goal_distance: tuple[float, float] = (4.2, 7.0), max_steps: int = rw.MAX_STEPS,
                 max_speed: float = 0.5, omega_max: float = 2.0, robot: RobotSpec | None = None):
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario, scenario_dir=scenario_dir, agents=agents)
        lo, hi = goal_distance
        if not (0 < lo <= hi and np.isfinite(hi)):
            raise ConfigError(f"goal_distance must be (lo, hi) with 0 < lo <= hi, got {goal_distance!r}")
        if not (isinstance(max_steps, int) and max_steps >= 1):
            raise ConfigError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        self.base_scenario = scenario
        self.goal_distance = (float(lo), float(hi))
        self.max_steps = max_steps
        self.max_speed, self.omega_max = float(max_speed), float(omega_max)
        robot = robot or RobotSpec()
        base = WorldConfig()
        config = WorldConfig(control_dt=CONTROL_DT, substeps=max(1, round(CONTROL_DT / base.dt)),
                             goal_radius=rw.GOAL_RADIUS, time_limit=(max_steps + 10) * CONTROL_DT, robot=robot)
        self.world = World(scenario, config)
        self.controller = Controller(robot=robot)
        self.inputs = DrlVoInputs()
        self.progress = rw.Progress()
        self._cells = self._start_cells()
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (OBS_SIZE,), np.float32)
        self._obs = None
        self._steps = 0
        self._bumps = 0

    def _start_cells(self) -> np.ndarray:
        """(K, 2) world positions of the free cells START_CLEARANCE from walls, connected to the scenario's start."""
        grid = self.world.global_planner.grid
        free = grid.distance > grid.inflation + (START_CLEARANCE - self.world.config.robot.radius)  # (nx, ny)
        labels, _ = ndimage.label(free)
        seed = self.base_scenario.start
        if seed is None:
            raise ConfigError(f"scenario {self.base_scenario.name} has no robot start to find its free space from")
        ix, iy = grid.cell_of(np.asarray(seed, float))
        label = labels[ix, iy]
        if label == 0:
            raise ConfigError(f"scenario {self.base_scenario.name}: its start {list(seed)} is not in free space")
        cells = np.argwhere(labels == label)
        return grid.centre_of(cells)

    def _draw_start_goal(self) -> tuple[np.ndarray, np.ndarray]:
        rng, cells = self.np_random, self._cells
        lo, hi = self.goal_distance
        for _ in range(100):
            start = cells[rng.integers(len(cells))]
            d = np.hypot(*(cells - start).T)
            options = np.nonzero((d >= lo) & (d <= hi))[0]
            if len(options):
                return start, cells[options[rng.integers(len(options))]]
        raise ConfigError(f"scenario {self.base_scenario.name}: no start with a goal {lo}-{hi} m away in 100 draws")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        world = self.world
        placed = False
        for _ in range(20):  # a start on top of a freshly spawned pedestrian is drawn again
            start, goal = self._draw_start_goal()
            world.scenario = replace(self.base_scenario, start=start, goal=goal)
            try:
                self._obs = world.reset(int(self.np_random.integers(2**31 - 1)))
            except CrowdFMError:  # the path planner found no way (a goal cut off by a pillar's inflation)
                continue
            placed = True
            crowd = world.crowd
            gaps = np.hypot(*(crowd.positions[crowd.valid] - world.robot.position).T)
            if not len(gaps) or gaps.min() >= SPAWN_CLEARANCE:
                break
        if not placed:
            raise ConfigError(f"scenario {self.base_scenario.name}: no reachable start and goal in 20 draws")
        self.controller = Controller(robot=world.config.robot)
        self.inputs.reset()
        self.progress.start(self._distance())
        self._steps = self._bumps = 0
        x = self.inputs.observe(world.raw_sensors())
        return x, {"outcome": None, "steps": 0, "start": start.tolist(), "goal": goal.tolist()}

    def _distance(self) -> float:
        return float(np.hypot(*(self.world.robot.position - self.world.scenario.goal)))

    def step(self, action):
        if self._obs is None:
            raise CrowdFMError("DrlVoEnv.step called before reset")
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise CrowdFMError(f"action must be two finite numbers in [-1, 1], got {np.asarray(action).tolist()}")
        world = self.world
        command = action_to_command(a, self.max_speed, self.omega_max)
        path = arc_poses(np.array([command[0]]), np.array([command[1]]), DEFAULT_BASIS.times)[0][0]  # (N, 2)
        plan = velocity_plan(path, command, DEFAULT_BASIS, self._obs, world.config.robot)
        self._obs, outcome = world.step(*self.controller.command(plan))
        self._steps += 1
        sensors = world.raw_sensors()
        x = self.inputs.observe(sensors)
        scan = self.inputs.last_scan
        self._bumps += int(rw.is_bump(scan))
        distance = self._distance()
        reached = outcome == "success"
        contact = outcome in ("collision_pedestrian", "collision_wall")
        timed_out = self._steps >= self.max_steps and not (reached or contact)
        theta_d = rw.vo_heading(self.inputs.last_subgoal, sensors.people, world.robot.v,
                                self.np_random.uniform(-np.pi, np.pi, rw.VO_HEADINGS))
        terms = {
            "goal": rw.goal_reward(distance, self.progress.step(distance), reached, timed_out),
            "collision": rw.collision_reward(scan, contact),
            "rotation": rw.rotation_reward(world.robot.omega),
            "vo": rw.vo_reward(theta_d),
        }
        if outcome is None and self._bumps >= MAX_BUMPS:
            outcome = "collision_bump"
        if outcome is None and timed_out:
            outcome = "timeout"
        info = {"outcome": outcome, "steps": self._steps, "reward_terms": terms, "is_success": reached}
        return x, float(sum(terms.values())), outcome is not None, False, info


def register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="crowdfm.train.drl_vo_env:DrlVoEnv")


register()

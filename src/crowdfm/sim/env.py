"""The gymnasium environment: `gymnasium.make("crowdfm.sim.env:crowdfm/CrowdNav-v0", scenario="plaza")`.

Action: Box [v, omega] within the robot's limits. Observation: a Dict of the `Observation` fields (ego frame;
masks as MultiBinary). `info["outcome"]` is None while running, else one of `world.OUTCOMES`. Reward: progress
towards the goal per step, +10 on success, -10 on a collision (a simple shaping for RL users; the benchmark does
not use it). Episodes end (terminated) on success or collision, truncated on timeout.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from crowdfm.errors import CrowdFMError
from crowdfm.observation import Observation
from crowdfm.sim.scenario import Scenario, load_scenario
from crowdfm.sim.world import World, WorldConfig

ENV_ID = "crowdfm/CrowdNav-v0"


class CrowdNavEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, scenario: str | Scenario = "corridor", config: WorldConfig | None = None, agents: int | None = None,
                 scenario_dir: str | None = None, start=None, goal=None):
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario, scenario_dir=scenario_dir, agents=agents, start=start, goal=goal)
        self.world = World(scenario, config)
        cfg = self.world.config
        rc = cfg.robot
        self.action_space = spaces.Box(low=np.array([0.0, -rc.omega_max], np.float32),
                                       high=np.array([rc.v_max, rc.omega_max], np.float32), dtype=np.float32)
        n_pts, n_peds = cfg.num_points, cfg.tracker.num_peds
        big = np.float32(1e3)
        vec2 = spaces.Box(-big, big, (2,), np.float32)
        self.observation_space = spaces.Dict({
            "points": spaces.Box(-big, big, (n_pts, 2), np.float32),
            "points_mask": spaces.MultiBinary(n_pts),
            "peds": spaces.Box(-big, big, (n_peds, 4), np.float32),
            "peds_mask": spaces.MultiBinary(n_peds),
            "heading": spaces.Box(-1.0, 1.0, (2,), np.float32),
            "subgoal": vec2,
            "goal": vec2,
            "velocity": vec2,
            "acceleration": vec2,
        })
        self._last_distance = 0.0

    @staticmethod
    def _to_gym(obs: Observation) -> dict:
        d = obs.as_dict()
        d["points_mask"] = d["points_mask"].astype(np.int8)
        d["peds_mask"] = d["peds_mask"].astype(np.int8)
        d["heading"] = np.clip(d["heading"], -1.0, 1.0)
        return d

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        obs = self.world.reset(seed)
        self._last_distance = float(np.linalg.norm(obs.goal))
        return self._to_gym(obs), {"outcome": None, "time": 0.0}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (2,):
            raise CrowdFMError(f"action must be (v, omega), got shape {action.shape}")
        if not np.all(np.isfinite(action)):
            raise CrowdFMError(f"action must be finite, got {action.tolist()}")
        obs, outcome = self.world.step(float(action[0]), float(action[1]))
        distance = float(np.linalg.norm(obs.goal))
        reward = self._last_distance - distance
        self._last_distance = distance
        if outcome == "success":
            reward += 10.0
        elif outcome in ("collision_pedestrian", "collision_wall"):
            reward -= 10.0
        terminated = outcome in ("success", "collision_pedestrian", "collision_wall")
        truncated = outcome == "timeout"
        return self._to_gym(obs), float(reward), terminated, truncated, {"outcome": outcome, "time": self.world.time}


def register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="crowdfm.sim.env:CrowdNavEnv")


register()  # `import crowdfm.sim.env` registers the id; `gym.make("crowdfm.sim.env:crowdfm/CrowdNav-v0")` imports it

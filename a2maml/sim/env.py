"""Gymnasium wrapper of the simulator and env registration."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import SimConfig
from .scenarios import SCENARIOS
from .simulator import make_sim

ENV_IDS = {cls.env_id: name for name, cls in SCENARIOS.items()}  # Gymnasium id -> scenario


def _flag(shape) -> spaces.Box:
    # Box(0, 1, int8) rather than MultiBinary: TorchRL's GymWrapper rejects multi-dim MultiBinary
    return spaces.Box(0, 1, shape, np.int8)


def observation_space(cfg: SimConfig) -> spaces.Dict:
    A, P = cfg.num_agents, cfg.lidar.num_points
    H, W = cfg.camera.height, cfg.camera.width
    return spaces.Dict({"agents": spaces.Dict({
        "rgb": spaces.Dict({"pixels": spaces.Box(0, 255, (A, 3, H, W), np.uint8), "available": _flag((A,))}),
        "lidar": spaces.Dict({
            "points": spaces.Box(-np.inf, np.inf, (A, P, 3), np.float32),
            "mask": _flag((A, P)), "available": _flag((A,))}),
        "valid": _flag((A,)),
        "in_range": _flag((A,)),
        "pose": spaces.Box(-np.inf, np.inf, (A, 3), np.float32),
        "speed": spaces.Box(-np.inf, np.inf, (A,), np.float32),
    })})


class DrivingEnv(gym.Env):
    """One scenario of the built-in simulator as a Gymnasium env.

    Action ``Discrete(2)``: 1 = brake. ``reset(seed=k)`` plays trail ``k``;
    ``reset()`` without a seed draws the trail seed from ``self.np_random``;
    ``options={"trail_seed": k}`` forces a trail. ``info`` carries the
    expert's label (``expert_brake``) and diagnostics (see docs/simulator.md).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenario: str, config: SimConfig | dict | None = None, render_mode=None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        cfg = config if isinstance(config, SimConfig) else SimConfig.from_dict(config)
        self.sim = make_sim(scenario, cfg)
        self.scenario, self.config, self.render_mode = scenario, cfg, render_mode
        self.observation_space = observation_space(cfg)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "trail_seed" in options:
            trail = int(options["trail_seed"])
        elif seed is not None:
            trail = int(seed)
        else:
            trail = int(self.np_random.integers(0, 2**31 - 1))
        return self.sim.reset(trail)

    def step(self, action):
        return self.sim.step(int(action))

    def render(self):
        if self.render_mode == "rgb_array":
            return self.sim.render_topdown()
        return None


def register_envs() -> list[str]:
    """Register the three env ids with Gymnasium (idempotent; ``import a2maml.sim`` calls it). Returns the ids."""
    for env_id, scenario in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="a2maml.sim.env:DrivingEnv", kwargs={"scenario": scenario})
    return list(ENV_IDS)

"""Built-in deterministic 2.5-D multi-agent driving simulator (see docs/simulator.md).

Replaces the paper's AutoCastSim/CARLA data: three accident-prone scenarios
(``overtaking``, ``left_turn``, ``red_light``) with ray-cast RGB cameras and
LiDARs on the ego and its collaborators, and a privileged braking expert.

Importing this package registers the Gymnasium ids (``register_envs``), as highway-env does:
``gym.make("a2maml/LeftTurn-v0")`` after ``import a2maml.sim``, or
``gym.make("a2maml.sim:a2maml/LeftTurn-v0")``, where Gymnasium imports the module first.
"""
from __future__ import annotations

from .config import CameraConfig, LidarConfig, SimConfig
from .env import DrivingEnv, register_envs
from .scenarios import SCENARIOS, Scenario
from .simulator import MIN_LIDAR_RETURNS, MIN_PIXELS, Simulator, make_sim

register_envs()

__all__ = ["SCENARIOS", "Scenario", "Simulator", "make_sim", "SimConfig", "CameraConfig", "LidarConfig",
           "DrivingEnv", "register_envs", "MIN_LIDAR_RETURNS", "MIN_PIXELS"]

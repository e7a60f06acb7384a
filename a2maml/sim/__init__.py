"""Built-in deterministic 2.5-D multi-agent driving simulator (see docs/simulator.md).

Replaces the paper's AutoCastSim/CARLA data: three accident-prone scenarios
(``overtaking``, ``left_turn``, ``red_light``) with ray-cast RGB cameras and
LiDARs on the ego and its collaborators, and a privileged braking expert.
"""
from __future__ import annotations

from .config import CameraConfig, LidarConfig, SimConfig
from .env import DrivingEnv, register_envs
from .scenarios import SCENARIOS, Scenario
from .simulator import MIN_LIDAR_RETURNS, MIN_PIXELS, Simulator, make_sim

__all__ = ["SCENARIOS", "Scenario", "Simulator", "make_sim", "SimConfig", "CameraConfig", "LidarConfig",
           "DrivingEnv", "register_envs", "MIN_LIDAR_RETURNS", "MIN_PIXELS"]

"""a2maml: uncertainty-aware multi-agent multimodal collaboration (A2MAML) and its baselines."""
__version__ = "0.1.0"

from .sim.env import register_envs as _register_envs

_register_envs()  # gymnasium ids a2maml/Overtaking-v0, a2maml/LeftTurn-v0, a2maml/RedLightViolation-v0

"""a2maml: uncertainty-aware multi-agent multimodal collaboration (A2MAML) and its baselines.

Importing the package imports nothing heavy: the gymnasium env ids are registered by
importing ``a2maml.sim`` (docs/simulator.md), so the models load without gymnasium.
"""
__version__ = "0.1.0"

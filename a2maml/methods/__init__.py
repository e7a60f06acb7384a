"""Registry of collaboration methods; importing this package registers all of them."""
from .base import METHODS, EncoderConfig, Method, MethodConfig, build_method, register_method
from . import a2maml  # noqa: F401  (registers a2maml, single_agent)

__all__ = ["METHODS", "EncoderConfig", "Method", "MethodConfig", "build_method", "register_method"]

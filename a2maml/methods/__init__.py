"""Registry of collaboration methods; importing this package registers all of them."""
from .base import METHODS, EncoderConfig, Method, MethodConfig, build_method, register_method
from . import a2maml  # noqa: F401  (registers a2maml, single_agent, a2maml_wo_*)
from . import v2vnet  # noqa: F401
from . import who2com  # noqa: F401
from . import when2com  # noqa: F401
from . import v2x_vit  # noqa: F401
from . import where2comm  # noqa: F401
from . import blind  # noqa: F401  (the sensor-blind control)

# methods that read ground truth by design (diagnostics, upper bounds): never competitors
ORACLE_METHODS = ("a2maml_oracle",)

__all__ = ["METHODS", "ORACLE_METHODS", "EncoderConfig", "Method", "MethodConfig", "build_method", "register_method"]

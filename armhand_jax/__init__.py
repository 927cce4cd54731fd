"""armhand_jax: differentiable modeling and control of multi-arm robots with multi-fingered hands.

Pure, jit-able functions of one world, batched over MJX worlds with ``jax.vmap`` and tuned by
gradient with optax. The thesis equations each function implements are cited in its docstring.
"""

from armhand_jax.errors import ArmhandError, ConfigError, InputError, SpecError
from armhand_jax.system import System

__version__ = "0.1.0"

__all__ = ["ArmhandError", "ConfigError", "InputError", "SpecError", "System", "__version__"]

"""attnops: swappable attention operators for DETR-style vision models.

Every operator family has a readable ``reference`` implementation and optimised ones,
reached through one registry::

    import attnops
    attnops.list_operators()                  # ['deformable', 'early_fusion', 'global', 'shifted_window']
    attnops.list_implementations("deformable")
    out = attnops.ms_deform_attn(value, shapes, starts, locs, weights, impl="auto")
"""

# The packages are bound under private names: `attnops.global_attention` is the function
# (the package of the same name would otherwise be shadowed half-way through this file).
from . import deformable as _deformable_pkg
from . import early_fusion as _early_fusion_pkg
from . import flops as _flops  # noqa: F401  (registers FLOP formulas FlopCounterMode lacks)
from . import global_attention as _global_attention_pkg
from . import shifted_window as _shifted_window_pkg
from .deformable import *  # noqa: F401,F403
from .early_fusion import *  # noqa: F401,F403
from .global_attention import *  # noqa: F401,F403
from .registry import (
    Implementation,
    Operator,
    Registry,
    UnknownImplementationError,
    UnknownOperatorError,
    get,
    list_implementations,
    list_operators,
    register_implementation,
    register_operator,
    registry,
    select,
)
from .shifted_window import *  # noqa: F401,F403

__version__ = "0.1.0"

__all__ = [
    "Implementation",
    "Operator",
    "Registry",
    "UnknownImplementationError",
    "UnknownOperatorError",
    "get",
    "list_implementations",
    "list_operators",
    "register_implementation",
    "register_operator",
    "registry",
    "select",
    *_deformable_pkg.__all__,
    *_early_fusion_pkg.__all__,
    *_global_attention_pkg.__all__,
    *_shifted_window_pkg.__all__,
]

"""attnops: swappable attention operators for DETR-style vision models.

Every operator family has a readable ``reference`` implementation and optimised ones,
reached through one registry::

    import attnops
    attnops.list_operators()                  # ['deformable', 'early_fusion', 'global', 'shifted_window']
    attnops.list_implementations("deformable")
    out = attnops.ms_deform_attn(value, shapes, starts, locs, weights, impl="auto")
"""

from . import deformable, early_fusion, global_attention, shifted_window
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
    *deformable.__all__,
    *early_fusion.__all__,
    *global_attention.__all__,
    *shifted_window.__all__,
]

"""The OASIS network and nothing else: config, parts, loss, parameter accounting.

Names are imported lazily so that the config does not drag timm and transformers into processes that never build
the network.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "OasisConfig": ".config",
    "OASIS": ".oasis",
    "OasisOutput": ".oasis",
    "LossParts": ".losses",
    "oasis_loss": ".losses",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name], __name__), name)

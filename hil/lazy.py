"""Import a heavy module only when it is first used.

The recipe of the Python documentation (``importlib.util.LazyLoader``): the module object exists at
once, its code runs on the first attribute access. A run with telemetry off then never pays the
0.3 to 0.5 s that importing Rerun takes.
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType


def lazy_import(name: str) -> ModuleType:
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module

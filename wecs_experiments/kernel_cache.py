"""Keep numba's on-disk cache of the batch kernels in step with their sources.

Numba (``cache=True``) keys a function's cached machine code on the file that holds it
(time stamp and size) and nothing else. The batch kernels call kernels of other modules
and take constants from them — :func:`wecs_experiments.batch_loop.run_periods` holds
the whole control period —, and numba compiles those into the caller's code: after an
edit of ``batch_plant.py`` or ``vehicle_sim/plant.py`` alone, or an update that changes
them, the cached loop would run the old plant. :func:`refresh` closes that hole: each
batch module calls it after its kernels are defined; it hashes every source the batch
kernels read and, where that digest differs from the one written beside the module's
cache, drops the module's cached code (numba compiles afresh at the first call).
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from typing import Any

from numba.core.dispatcher import Dispatcher

_ROOT = Path(__file__).resolve().parent.parent
#: The sources the batch kernels are compiled from (their own files and what they import).
SOURCES = (
    *sorted(str(p.relative_to(_ROOT)) for p in (_ROOT / "wecs_experiments").glob("batch*.py")),
    "wecs_experiments/metrics.py",
    "wecs_service/angles.py",
    "wecs_service/control/observer_kernel.py",
    "wecs_service/control/guidance.py",
    "wecs_service/control/valve.py",
    *sorted(str(p.relative_to(_ROOT)) for p in (_ROOT / "vehicle_sim").glob("*.py")),
)

_digest: str | None = None


def sources_digest() -> str:
    """SHA-256 over :data:`SOURCES` (names and contents)."""
    global _digest
    if _digest is None:
        h = hashlib.sha256()
        for name in SOURCES:
            h.update(name.encode())
            h.update((_ROOT / name).read_bytes())
        _digest = h.hexdigest()
    return _digest


def refresh(module_name: str) -> None:
    """Drop the cached machine code of the cached kernels in module ``module_name`` if
    it was compiled from other sources than the ones here (see the module docstring)."""
    caches: list[Any] = []
    for value in vars(sys.modules[module_name]).values():
        if not isinstance(value, Dispatcher) or value.py_func.__module__ != module_name:
            continue  # not a kernel, or one imported from elsewhere
        cache = getattr(value, "_cache", None)
        if getattr(cache, "cache_path", None):
            caches.append(cache)
    if not caches:
        return
    stamp = Path(caches[0].cache_path) / f"{module_name}.sources"
    digest = sources_digest()
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    for cache in caches:
        cache.flush()
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        pass  # a read-only cache: numba will not write there either

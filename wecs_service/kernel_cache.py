"""Keep numba's on-disk cache of compiled kernels in step with their sources.

Numba (``cache=True``) keys a function's cached machine code on the file that holds it
(time stamp and size) and nothing else. A kernel that calls kernels of other modules, or
takes constants from them, has those compiled into its own code: after an edit of such a
module alone, or an update that changes it, the cached kernel would run the old code.
:func:`refresh` closes that hole: a module calls it after its kernels are defined, with
the sources they are compiled from; it hashes them and, where that digest differs from
the one written beside the module's cache, drops the module's cached code (numba
compiles afresh at the first call).
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from typing import Any

from numba.core.dispatcher import Dispatcher

#: The repository's root: source names are relative to it.
ROOT = Path(__file__).resolve().parent.parent

_digests: dict[tuple[str, ...], str] = {}


def sources_digest(sources: tuple[str, ...]) -> str:
    """SHA-256 over ``sources`` (names relative to :data:`ROOT`, and contents)."""
    if sources not in _digests:
        h = hashlib.sha256()
        for name in sources:
            h.update(name.encode())
            h.update((ROOT / name).read_bytes())
        _digests[sources] = h.hexdigest()
    return _digests[sources]


def refresh(module_name: str, sources: tuple[str, ...]) -> None:
    """Drop the cached machine code of the cached kernels in module ``module_name`` if
    it was compiled from other ``sources`` than the ones here (see the module docstring)."""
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
    digest = sources_digest(sources)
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

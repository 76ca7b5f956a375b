"""Keep numba's on-disk cache of the batch kernels in step with their sources.

The batch kernels call kernels of other modules and take constants from them —
:func:`wecs_experiments.batch_loop.run_periods` holds the whole control period —, and
numba compiles those into the caller's code, while it keys the cache on the caller's file
alone (:mod:`wecs_service.kernel_cache`): after an edit of ``batch_plant.py`` or
``vehicle_sim/plant.py`` alone, or an update that changes them, the cached loop would run
the old plant. Each batch module calls :func:`refresh` after its kernels are defined; it
drops the module's cached code when the digest of :data:`SOURCES` changed.
"""

from __future__ import annotations

from wecs_service import kernel_cache

_ROOT = kernel_cache.ROOT
#: The sources the batch kernels are compiled from (their own files and what they import).
SOURCES = (
    *sorted(str(p.relative_to(_ROOT)) for p in (_ROOT / "wecs_experiments").glob("batch*.py")),
    "wecs_experiments/metrics.py",
    "wecs_service/angles.py",
    "wecs_service/control/law_kernels.py",
    "wecs_service/control/observer_kernel.py",
    "wecs_service/control/guidance.py",
    "wecs_service/control/valve.py",
    *sorted(str(p.relative_to(_ROOT)) for p in (_ROOT / "vehicle_sim").glob("*.py")),
)


def sources_digest() -> str:
    """SHA-256 over :data:`SOURCES` (names and contents)."""
    return kernel_cache.sources_digest(SOURCES)


def refresh(module_name: str) -> None:
    """Drop the cached machine code of the cached kernels in module ``module_name`` if
    it was compiled from other sources than :data:`SOURCES`."""
    kernel_cache.refresh(module_name, SOURCES)

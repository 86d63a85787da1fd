"""The settings of the fit's compiled kernels (numba), in one place.

Every kernel is cached on disk (compiled once per machine), releases the GIL, and uses
numpy's error model: a float division by zero gives ±inf or NaN, as numpy's does,
instead of a test and a Python exception per division. Those tests kept numba from
vectorising the kernels' loops (the GGX lobe of :mod:`fitter.baseline_kernels` ran 4.5
times as long with them); the kernels guard their divisions themselves, and the results
are the same to the bit (docs/benchmarks.md, "Compiled kernels, bit for bit").
"""
from __future__ import annotations

import numba

_OPTIONS = {"cache": True, "nogil": True, "error_model": "numpy"}


def kernel(fn=None, **options):
    """``numba.njit`` with the fit's settings (and any ``options``, e.g. ``inline``):
    ``@kernel`` or ``@kernel(inline="always")``."""
    jit = numba.njit(**_OPTIONS, **options)
    return jit if fn is None else jit(fn)

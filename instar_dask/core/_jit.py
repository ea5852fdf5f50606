"""The only place numba options live.

* ``error_model="numpy"``: no ZeroDivisionError branch on ``/`` (it blocks SIMD).
* no fastmath: kernels must be bit-reproducible and NaN-aware.
* ``cache=True``: compiled once per machine, on first use (import compiles nothing).
* ``nogil=True``: Dask worker threads may run kernels concurrently.
"""

import numba

JIT_OPTIONS = {"cache": True, "nogil": True, "error_model": "numpy", "fastmath": False}


def njit(*args, **kwargs):
    """``numba.njit`` with the project's options (overridable per function)."""
    opts = {**JIT_OPTIONS, **kwargs}
    if args and callable(args[0]):
        return numba.njit(**opts)(args[0])
    return numba.njit(*args, **opts)

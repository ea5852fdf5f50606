"""The only place numba options live.

* ``error_model="numpy"``: no ZeroDivisionError branch on ``/`` (it blocks SIMD).
* no fastmath: kernels must be bit-reproducible and NaN-aware.
* ``cache=True``: compiled once per machine, on first use (import compiles nothing).
* ``nogil=True``: Dask worker threads may run kernels concurrently.
* 512-bit vectors on AVX-512 CPUs (:func:`allow_512_bit_vectors`, applied at import).
* ``refcounts=False`` (per function, :func:`njit`): no reference counting.
"""

import os

import numba

JIT_OPTIONS = {"cache": True, "nogil": True, "error_model": "numpy", "fastmath": False}

VECTOR_BITS_ENV = "INSTAR_DASK_VECTOR_BITS"
_WIDE_MARK = ",-prefer-256-bit"  # ends every NUMBA_CPU_FEATURES value this module sets


def allow_512_bit_vectors() -> bool:
    """Let LLVM vectorise with 512-bit registers on AVX-512 CPUs; True if it now does.

    LLVM tunes Intel AVX-512 server cores (skylake-avx512 and later) to prefer 256-bit
    vectors, so the batched kernels' lane loops get ymm code. On the 2-core Xeon Skylake-SP
    VM the navigation kernel ran 31-41 ns per case-step with zmm code against 47-63 ns with
    the default (back to back, one core). The same operations run in the same order on each
    lane whatever the width, so results are bit for bit the same.

    Done through ``NUMBA_CPU_FEATURES`` (this host's features + ``-prefer-256-bit``),
    exported so that worker processes compile the same code. A value of ours inherited from
    another host (a batch job started with the submitting shell's environment) is derived
    again from this host's CPU. Nothing changes when the user set ``NUMBA_CPU_NAME`` or their
    own ``NUMBA_CPU_FEATURES``; without AVX-512 or with ``INSTAR_DASK_VECTOR_BITS=256``
    LLVM's choice stands. It takes effect only if numba has compiled nothing in this process
    yet (numba fixes its target machine at the first compilation).
    """
    bits = os.environ.get(VECTOR_BITS_ENV, "512").strip()
    if bits not in ("256", "512"):
        raise ValueError(f"{VECTOR_BITS_ENV}={bits!r}: expected 512 (the default) or 256 (LLVM's "
                         f"own choice on Intel AVX-512 CPUs); unset it or set one of those")
    inherited = os.environ.get("NUMBA_CPU_FEATURES")
    ours = inherited is not None and inherited.endswith(_WIDE_MARK)
    if "NUMBA_CPU_NAME" in os.environ or (inherited is not None and not ours):
        return ours  # the user's own target
    wanted = None
    if bits == "512":
        import llvmlite.binding as llb

        try:
            features = llb.get_host_cpu_features()
        except RuntimeError:  # not every platform reports features
            features = {}
        if features.get("avx512f", False):
            wanted = features.flatten() + _WIDE_MARK
    if wanted != inherited:
        if wanted is None:
            del os.environ["NUMBA_CPU_FEATURES"]
        else:
            os.environ["NUMBA_CPU_FEATURES"] = wanted
        numba.core.config.reload_config()
    return wanted is not None


WIDE_VECTORS = allow_512_bit_vectors()  # True: kernels compiled with 512-bit vectors


def njit(*args, refcounts=True, **kwargs):
    """``numba.njit`` with the project's options (overridable per function).

    ``refcounts=False`` compiles without numba's runtime (``_nrt=False``): the function
    neither increments nor decrements the reference count of the arrays it binds. Every array
    argument of a numba function otherwise costs two atomic read-modify-writes (about 20
    cycles each) per call, inlined or not, which numba's reference-count pruning does not
    remove across loops and branches: they took more than half the time of the FADS
    estimator. Only for functions that allocate nothing (numba refuses to compile one that
    does: "NRT required but not enabled") and return or store no array. Callees are compiled
    with their own options: the ones that take arrays need the option too.
    """
    if not refcounts:
        kwargs["_nrt"] = False
    opts = {**JIT_OPTIONS, **kwargs}
    if args and callable(args[0]):
        return numba.njit(**opts)(args[0])
    return numba.njit(*args, **opts)

"""The kernels' numba options (core._jit): the vector width and the refcount-free functions."""

import os
import subprocess
import sys

import llvmlite.binding as llb
import pytest

PROBE = ("import os, instar_dask.core._jit as j; "
         "print(j.WIDE_VECTORS, os.environ.get('NUMBA_CPU_FEATURES', ''))")


def _probe(**env):
    base = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CPU")
            and k != "INSTAR_DASK_VECTOR_BITS"}
    return subprocess.run([sys.executable, "-c", PROBE], env={**base, **env}, capture_output=True,
                          text=True, timeout=120)


HAS_AVX512 = bool(llb.get_host_cpu_features().get("avx512f", False))


def test_wide_vectors_follow_the_cpu():
    r = _probe()
    assert r.returncode == 0, r.stderr
    wide, features = r.stdout.split(" ", 1)
    assert wide == str(HAS_AVX512)
    if HAS_AVX512:
        assert features.strip().endswith(",-prefer-256-bit") and "+avx512f" in features
    else:
        assert features.strip() == ""


def test_a_setting_of_ours_from_another_host_is_derived_again():
    foreign = "+64bit,+sse2,+avx512f,-prefer-256-bit"  # what another machine's run exported
    r = _probe(NUMBA_CPU_FEATURES=foreign)
    assert r.returncode == 0, r.stderr
    wide, features = r.stdout.split(" ", 1)
    assert wide == str(HAS_AVX512) and features.strip() != foreign
    assert features.strip() == (llb.get_host_cpu_features().flatten() + ",-prefer-256-bit" if HAS_AVX512 else "")
    r = _probe(NUMBA_CPU_FEATURES=foreign, INSTAR_DASK_VECTOR_BITS="256")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_user_settings_win():
    r = _probe(INSTAR_DASK_VECTOR_BITS="256")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
    r = _probe(NUMBA_CPU_NAME="haswell")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
    r = _probe(NUMBA_CPU_FEATURES="+avx2,+fma")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False +avx2,+fma"


@pytest.mark.parametrize("value", ["128", "wide"])
def test_bad_vector_bits_is_named(value):
    r = _probe(INSTAR_DASK_VECTOR_BITS=value)
    assert r.returncode != 0
    assert f"INSTAR_DASK_VECTOR_BITS={value!r}" in r.stderr and "512" in r.stderr and "256" in r.stderr


def _walk(axis, x):  # a loop and branches over an array argument, as the kernels have
    i = 0
    while i < axis.shape[0] - 1 and axis[i + 1] <= x:
        i += 1
    return i


def test_refcounts_false_compiles_without_reference_counting():
    import numpy as np

    from instar_dask.core._jit import njit

    axis = np.linspace(0.0, 1.0, 11)
    for refcounts, expect_counts in ((True, True), (False, False)):
        f = njit(cache=False, refcounts=refcounts)(_walk)
        assert f(axis, 0.55) == 5
        ir = f.inspect_llvm(f.signatures[0])
        assert ("NRT_incref" in ir or "NRT_decref" in ir) == expect_counts


def test_refcounts_false_refuses_to_allocate():
    import numba
    import numpy as np

    from instar_dask.core._jit import njit

    f = njit(cache=False, refcounts=False)(lambda n: np.zeros(n).sum())
    with pytest.raises(numba.core.errors.NumbaError, match="NRT required|Only accept returning of array"):
        f(3)  # the message depends on where numba meets the allocation
    g = njit(cache=False, refcounts=False)(lambda a: a[:, :].sum())  # views allocate nothing
    assert g(np.ones((2, 3))) == 6.0


def test_the_hot_kernels_stay_free_of_reference_counts():
    """The per-time and per-node work: with counts the FADS estimator ran 2.3x slower."""
    from instar_dask.core import aero, atmosphere, fads, navigation

    hot = (fads._inner_pass, fads._inner, fads._covariance_pass, fads.port_model, fads.chol_solve4,
           aero.locate_from, atmosphere.atm_step, navigation._blk_post, navigation._blk_atm,
           navigation._atm_iterate, navigation._pece_blocks)
    assert [f.__name__ for f in hot if f.targetoptions.get("_nrt", True)] == []

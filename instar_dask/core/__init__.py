"""Pure numerical kernels: numpy + numba + math only (no dask, xarray, zarr or files).

Array conventions inside kernels: vectors are ``(3,)``, histories ``(time, axis)``;
batched kernels hold cases along the last axis so that LLVM vectorises across cases.
Quaternions are scalar last, ``q = [q1, q2, q3, q4]``; ``A(q)`` maps M -> vehicle.
"""

"""Unchecked element loads and stores for the hot loops.

``load(arr, i)`` / ``store(arr, i, value)`` address element ``i`` of the array's flat data
(C order) with ``getelementptr inbounds``: no negative-index wraparound and no bounds check.
Numba's own indexing adds the wraparound, which leaves LLVM unable to prove the lanes of a
loop independent ("too many SCEV assumptions"), so the loop stays scalar; with these the
navigation kernel's lane loops compile to vector code. Only for offsets the caller has
proven in range (tests run with ``NUMBA_BOUNDSCHECK=1`` do not see these accesses).
"""

from __future__ import annotations

from numba import types
from numba.extending import intrinsic


@intrinsic
def load(typingctx, arr, idx):
    """arr.flat[idx] (arr C-contiguous, 0 <= idx < arr.size)."""
    if not isinstance(arr, types.Array) or not isinstance(idx, types.Integer):
        return None

    def codegen(context, builder, sig, args):
        ary = context.make_array(sig.args[0])(context, builder, args[0])
        i = context.cast(builder, args[1], sig.args[1], types.intp)
        return builder.load(builder.gep(ary.data, [i], inbounds=True))

    return arr.dtype(arr, idx), codegen


@intrinsic
def store(typingctx, arr, idx, val):
    """arr.flat[idx] = val (arr C-contiguous, 0 <= idx < arr.size)."""
    if not isinstance(arr, types.Array) or not isinstance(idx, types.Integer):
        return None

    def codegen(context, builder, sig, args):
        ary = context.make_array(sig.args[0])(context, builder, args[0])
        i = context.cast(builder, args[1], sig.args[1], types.intp)
        v = context.cast(builder, args[2], sig.args[2], sig.args[0].dtype)
        builder.store(v, builder.gep(ary.data, [i], inbounds=True))
        return context.get_dummy_value()

    return types.void(arr, idx, val), codegen

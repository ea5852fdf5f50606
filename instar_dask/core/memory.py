"""Unchecked element loads and stores for the hot loops.

``load(arr, i)`` / ``store(arr, i, value)`` address element ``i`` of the array's flat data
(C order) with ``getelementptr inbounds``: no negative-index wraparound and no bounds check.
Numba's own indexing adds the wraparound, which leaves LLVM unable to prove the lanes of a
loop independent ("too many SCEV assumptions"), so the loop stays scalar; with these the
navigation kernel's lane loops compile to vector code. Only for offsets the caller has
proven in range (tests run with ``NUMBA_BOUNDSCHECK=1`` do not see these accesses).

``align_stack()`` makes the calling kernel keep its stack frame 64-byte aligned, so that its
spilled 512-bit vectors never straddle two cache lines.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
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


@intrinsic
def align_stack(typingctx):
    """Realign the calling function's stack frame to 64 bytes (call it first in a kernel).

    LLVM spills a 512-bit register to a 64-byte slot only in a frame it realigns; it decides
    that before register allocation, when the spills are not known yet, so a kernel whose only
    wide stack objects are its spills gets unaligned ones (``vmovupd`` at 16 or 32 mod 64).
    On Intel cores each of those loads and stores straddles two cache lines; the navigation
    kernel has ~175 per 8-lane step, and aligning them made it ~9 % faster on a Skylake-SP
    core (AMD's 2 x 256-bit halves do not straddle). This allocates one 64-byte-aligned slot
    in the entry block and hands its address to an empty side-effecting ``asm`` so that no
    pass removes it: the frame is realigned and the spill slots get 64-byte alignment.
    """

    def codegen(context, builder, sig, args):
        slot = cgutils.alloca_once(builder, ir.ArrayType(ir.DoubleType(), 8))
        slot.align = 64
        builder.asm(ir.FunctionType(ir.VoidType(), [slot.type]), "", "r", [slot], side_effect=True)
        return context.get_dummy_value()

    return types.void(), codegen

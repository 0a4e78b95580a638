"""Acquire/release accesses to int64 vectors shared between the hard loop and Python threads.

Numba intrinsics that emit LLVM ``load atomic acquire`` / ``store atomic
release`` / ``fence acquire``: plain ``mov`` instructions on x86-64 that forbid
the compiler to reorder the accesses around them, and the required barriers on
weakly ordered CPUs (``docs/telemetry.md``, memory ordering).
"""

from __future__ import annotations

from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


def _elem_ptr(context, builder, arrty, arr, index, indexty):
    ary = context.make_array(arrty)(context, builder, arr)
    index = context.cast(builder, index, indexty, types.intp)
    return cgutils.get_item_pointer(context, builder, arrty, ary, [index],
                                    wraparound=False)


def _check_i64_vector(arr, i):
    return (isinstance(arr, types.Array) and arr.dtype == types.int64
            and arr.ndim == 1 and isinstance(i, types.Integer))


@intrinsic
def load_acquire(typingctx, arr, i):
    """``arr[i]`` as an LLVM ``load atomic acquire`` (int64 1-D arrays)."""
    if not _check_i64_vector(arr, i):
        return None

    def codegen(context, builder, sig, args):
        ptr = _elem_ptr(context, builder, sig.args[0], args[0], args[1], sig.args[1])
        return builder.load_atomic(ptr, "acquire", 8)

    return types.int64(arr, i), codegen


@intrinsic
def store_release(typingctx, arr, i, value):
    """``arr[i] = value`` as an LLVM ``store atomic release``."""
    if not (_check_i64_vector(arr, i) and isinstance(value, types.Integer)):
        return None

    def codegen(context, builder, sig, args):
        ptr = _elem_ptr(context, builder, sig.args[0], args[0], args[1], sig.args[1])
        val = context.cast(builder, args[2], sig.args[2], types.int64)
        builder.store_atomic(val, ptr, "release", 8)
        return context.get_dummy_value()

    return types.void(arr, i, value), codegen


@intrinsic
def fence_acquire(typingctx):
    """LLVM ``fence acquire``: earlier loads complete before later accesses."""

    def codegen(context, builder, sig, args):
        builder.fence("acquire")
        return context.get_dummy_value()

    return types.void(), codegen

"""Calling C functions from compiled kernels through their addresses: one factory for every entry point.

A ctypes function used as a numba global pins its address into the machine
code, which then cannot be cached on disk. Here the address is data (an int64
in a state vector) and :func:`c_function` makes a numba intrinsic that calls
through it, so the machine code is the same for any library and any process.
Used for libc's clocks (:mod:`piezo_rt.runtime.clock`) and NI-DAQmx's
wait/read/write (:mod:`piezo_rt.runtime.daqmx`).
"""

from __future__ import annotations

from numba import types
from numba.extending import intrinsic

#: C argument kinds: 32-bit int, double, and a pointer passed as an int64 address (0: NULL)
KINDS = ("i32", "f64", "ptr")


def c_function(argtypes, doc=""):
    """An intrinsic ``f(fn, *args) -> int32`` calling ``int32 fn(argtypes...)`` at the address ``fn``.

    Parameters
    ----------
    argtypes : tuple of str
        One of :data:`KINDS` per C argument.
    doc : str
        The C prototype, for the intrinsic's docstring.
    """
    argtypes = tuple(argtypes)
    if any(a not in KINDS for a in argtypes):
        raise ValueError(f"argument kinds must be among {KINDS}, got {argtypes}")

    @intrinsic
    def call(typingctx, fn, *args):
        if len(args) == 1 and isinstance(args[0], types.BaseTuple):
            args = tuple(args[0])
        if not isinstance(fn, types.Integer) or len(args) != len(argtypes):
            return None
        for kind, t in zip(argtypes, args):
            if not isinstance(t, types.Float if kind == "f64" else types.Integer):
                return None

        def codegen(context, builder, signature, llargs):
            from llvmlite import ir
            i32, f64, i8p = ir.IntType(32), ir.DoubleType(), ir.IntType(8).as_pointer()
            ll = {"i32": i32, "f64": f64, "ptr": i8p}
            fnty = ir.FunctionType(i32, [ll[a] for a in argtypes])
            f = builder.inttoptr(context.cast(builder, llargs[0], signature.args[0], types.int64), fnty.as_pointer())
            values = []
            for i, (kind, t) in enumerate(zip(argtypes, signature.args[1])):
                v = builder.extract_value(llargs[1], i)
                if kind == "ptr":
                    values.append(builder.inttoptr(context.cast(builder, v, t, types.int64), i8p))
                else:
                    values.append(context.cast(builder, v, t, types.int32 if kind == "i32" else types.float64))
            return builder.call(f, values)

        return types.int32(fn, types.StarArgTuple(args)), codegen

    call.__doc__ = doc
    return call

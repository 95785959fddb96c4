"""numpy's own float64 loops for arcsin, arctan, tan, arctan2 and power, called from the compiled kernels.

Compiled code calls the C library's arcsin, ... pow, and on some CPUs (an AVX-512 one: numpy's own vector
loops) those differ from numpy's in the last bit. There the kernels used to leave them to numpy over
arrays between kernel calls (kernels.py, "numpy's part", still the fallback), about fifty numpy calls a
frame. Here the kernels call numpy's own loop for each, one float at a time, at the cost of a C call:

* At import, each ufunc's float64 loop is read from its C struct (numpy's public PyUFuncObject: after the
  object header, nin, nout, nargs, identity, then the `functions` and `data` arrays and ntypes; checked
  against the ufunc's own nin, nout, ntypes and name, and its loop's data must be NULL) and registered
  with LLVM as the symbol `fastsim_numpy_<name>`. Compiled code names the symbol, not the address, so
  numba's on-disk cache stays valid in every process.
* `arcsin(x)` ... `power(x, y)` are numba intrinsics that call that loop with n = 1 and unit strides,
  as numpy does for a one-element array: `loop(char **args, npy_intp *dims, npy_intp *steps, NULL)`.
* Where a loop cannot be read (REACHED False: another numpy layout), the symbol is a compiled function
  of the same signature that calls the C library's, as the kernels did before; kernels._libm_exact() then
  decides as it did.

kernels._libm_exact() compares what the kernels compute with numpy's on every float it samples, so a
loop that gave other bits would turn the kernels' own functions off, whichever way they were reached.
"""

from __future__ import annotations

import ctypes
import math
import os

import numpy as np

try:
    import numba
    from llvmlite import binding as llvm
    from llvmlite import ir
    from numba.core import cgutils
    from numba.extending import intrinsic
except ImportError:  # pragma: no cover - numba is in requirements.txt; without it the kernels are off
    numba = None

# name -> (the ufunc, its float64 loop's signature)
FUNCTIONS = {"arcsin": (np.arcsin, "d->d"), "arctan": (np.arctan, "d->d"), "tan": (np.tan, "d->d"),
             "arctan2": (np.arctan2, "dd->d"), "power": (np.power, "dd->d")}

_POINTER = ctypes.sizeof(ctypes.c_void_p)
_HEADER = ctypes.sizeof(ctypes.c_ssize_t) + _POINTER  # PyObject_HEAD: the reference count and the type
_INT = ctypes.sizeof(ctypes.c_int)


def loop_address(ufunc: np.ufunc, signature: str) -> int | None:
    """The address of `ufunc`'s loop for `signature` ("dd->d"), read from its PyUFuncObject, or None where
    the struct does not read as numpy's public layout says (then nothing here trusts it)."""
    if not isinstance(ufunc, np.ufunc) or signature not in ufunc.types:
        return None
    base = id(ufunc)
    nin, nout = (ctypes.c_int.from_address(base + _HEADER + k * _INT).value for k in (0, 1))
    functions_at = base + _HEADER + 4 * _INT                   # after nin, nout, nargs, identity
    ntypes = ctypes.c_int.from_address(functions_at + 2 * _POINTER).value
    if (nin, nout, ntypes) != (ufunc.nin, ufunc.nout, ufunc.ntypes):
        return None  # (checked before any pointer is followed)
    name_at = functions_at + 2 * _POINTER + 2 * _INT           # after ntypes and reserved1
    functions, data, name = (ctypes.c_void_p.from_address(at).value for at in
                             (functions_at, functions_at + _POINTER, name_at))
    if not functions or not name or ctypes.string_at(name) != ufunc.__name__.encode():
        return None
    index = ufunc.types.index(signature)
    if data and ctypes.c_void_p.from_address(data + index * _POINTER).value:
        return None  # a loop that needs its data pointer (a generic loop around a C function): not called here
    return ctypes.c_void_p.from_address(functions + index * _POINTER).value or None


def _symbol(name: str) -> str:
    return f"fastsim_numpy_{name}"


def _c_library_loops() -> dict:
    """Loops of numpy's signature (n = 1 only, as the intrinsics call them) that call the C library's
    function: the symbols' targets where numpy's loops cannot be read."""
    pointer = numba.types.CPointer(numba.types.float64)
    signature = numba.types.void(numba.types.CPointer(pointer), numba.types.voidptr, numba.types.voidptr,
                                 numba.types.voidptr)

    @numba.cfunc(signature)
    def arcsin(args, dims, steps, data):
        args[1][0] = math.asin(args[0][0])

    @numba.cfunc(signature)
    def arctan(args, dims, steps, data):
        args[1][0] = math.atan(args[0][0])

    @numba.cfunc(signature)
    def tan(args, dims, steps, data):
        args[1][0] = math.tan(args[0][0])

    @numba.cfunc(signature)
    def arctan2(args, dims, steps, data):
        args[2][0] = math.atan2(args[0][0], args[1][0])

    @numba.cfunc(signature)
    def power(args, dims, steps, data):
        args[2][0] = math.pow(args[0][0], args[1][0])

    return {"arcsin": arcsin, "arctan": arctan, "tan": tan, "arctan2": arctan2, "power": power}


# FASTSIM_NUMPY_LOOPS=0 takes the C library's functions, as on a numpy whose loops cannot be read (a test
# runs the kernels' checks that way).
_ADDRESSES = {name: loop_address(*entry) for name, entry in FUNCTIONS.items()}
REACHED = (os.environ.get("FASTSIM_NUMPY_LOOPS", "1") != "0" and all(_ADDRESSES.values())
           and _POINTER == 8)  # the intrinsics pass npy_intp as 64 bits
_FALLBACKS = {}  # the C library's loops, kept alive while their addresses are registered
if numba is not None:
    if not REACHED:
        _FALLBACKS = _c_library_loops()
    for _name in FUNCTIONS:
        llvm.add_symbol(_symbol(_name), _ADDRESSES[_name] if REACHED else _FALLBACKS[_name].address)


def _loop_call(name: str, nin: int):
    """A numba intrinsic of `nin` float64 arguments that calls the symbol of `name`'s loop on them."""
    float64 = numba.types.float64

    def typer(typingctx, *operands):
        if len(operands) != nin or not all(isinstance(t, numba.types.Float) for t in operands):
            return None
        return float64(*([float64] * nin)), codegen

    def codegen(context, builder, signature, args):
        f64, i64, i8p = ir.DoubleType(), ir.IntType(64), ir.IntType(8).as_pointer()
        loop_type = ir.FunctionType(ir.VoidType(), [i8p.as_pointer(), i64.as_pointer(), i64.as_pointer(), i8p])
        loop = cgutils.get_or_insert_function(builder.module, loop_type, _symbol(name))
        operands = [context.cast(builder, v, t, float64) for v, t in zip(args, signature.args)]
        cells = cgutils.alloca_once(builder, f64, size=nin + 1)     # the operands, then the result
        pointers = cgutils.alloca_once(builder, i8p, size=nin + 1)  # args: a pointer to each cell
        steps = cgutils.alloca_once(builder, i64, size=nin + 1)     # unit strides, as for a 1-element array
        for k in range(nin + 1):
            cell = builder.gep(cells, [ir.Constant(i64, k)])
            if k < nin:
                builder.store(operands[k], cell)
            builder.store(builder.bitcast(cell, i8p), builder.gep(pointers, [ir.Constant(i64, k)]))
            builder.store(ir.Constant(i64, 8), builder.gep(steps, [ir.Constant(i64, k)]))
        count = cgutils.alloca_once_value(builder, ir.Constant(i64, 1))  # dims: n = 1
        builder.call(loop, [pointers, count, steps, ir.Constant(i8p, None)])
        return builder.load(builder.gep(cells, [ir.Constant(i64, nin)]))

    if nin == 1:
        def typer_1(typingctx, x):
            return typer(typingctx, x)
        typer_1.__name__ = typer_1.__qualname__ = f"numpy_{name}"
        return intrinsic(typer_1)

    def typer_2(typingctx, x, y):
        return typer(typingctx, x, y)
    typer_2.__name__ = typer_2.__qualname__ = f"numpy_{name}"
    return intrinsic(typer_2)


if numba is not None:
    arcsin, arctan, tan = (_loop_call(name, 1) for name in ("arcsin", "arctan", "tan"))
    arctan2, power = (_loop_call(name, 2) for name in ("arctan2", "power"))

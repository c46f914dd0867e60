"""Compiled CasADi Functions: C code generation with a cached shared library, and a
zero-conversion evaluator (what a hot loop needs from a CasADi Function).

Shared by the controllers (:mod:`deepleng_ctrl.control.nmpc_model`, which re-exports both
names) and the estimator (:mod:`deepleng_ctrl.estimation.compiled`), which must not import
``control`` (the data flows one way: model -> planning -> estimation -> control).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["BufferedFunction", "compile_function"]

_CC_FLAGS = ("-O1", "-shared", "-fPIC")


def _cache_dir() -> Path:
    base = os.environ.get("DEEPLENG_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME") or
                                                             os.path.expanduser("~/.cache"), "deepleng_ctrl")
    return Path(base) / "casadi"


def compile_function(fun: ca.Function, cache_dir=None) -> ca.Function:
    """``fun`` compiled to C (CasADi code generation, ``cc -O1``) and loaded as an external.

    The shared library is cached under ``cache_dir`` (default ``$DEEPLENG_CACHE/casadi`` or
    ``~/.cache/deepleng_ctrl/casadi``) by the SHA-256 of the generated source and the flags,
    written atomically (compile to a temporary name, then rename), so a vehicle with other
    numbers gets another file and concurrent processes never load a half-written one.
    Measured (bench/bench_nmpc.py): the interval Function of the default vehicle has ~167k SX
    instructions; CasADi's SX virtual machine evaluates 20 of them in ~22 ms, the compiled
    code in ~1.3 ms; compiling takes ~20 s once.  Raises RuntimeError with the compiler's
    output if no C compiler is found or compilation fails.
    """
    name = fun.name()
    cg = ca.CodeGenerator(name, {"with_header": False})
    cg.add(fun)
    src = cg.dump()
    digest = hashlib.sha256((src + " ".join(_CC_FLAGS)).encode()).hexdigest()[:20]
    root = Path(cache_dir) if cache_dir is not None else _cache_dir()
    lib = root / f"{name}_{digest}.so"
    if not lib.exists():
        cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        if cc is None:
            raise RuntimeError("compile_function: no C compiler (cc/gcc) found; set CC")
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=root) as tmp:
            c_file = Path(tmp) / f"{name}.c"
            c_file.write_text(src)
            out = Path(tmp) / lib.name
            proc = subprocess.run([cc, *_CC_FLAGS, "-o", str(out), str(c_file), "-lm"], capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"compile_function: {cc} failed ({proc.returncode}): {proc.stderr[-2000:]}")
            os.replace(out, lib)
    return ca.external(name, str(lib))


class BufferedFunction:
    """A ``casadi.Function`` evaluated through its buffer API (``Function.buffer``): inputs and
    outputs live in preallocated numpy arrays, so a call converts nothing.  (Converting a
    16 x 740 DM result to numpy costs ~1 ms here, as much as evaluating 20 compiled
    intervals.)

    ``__call__(*args)`` copies each argument into its input buffer in column-major order
    (``np.asarray(arg).reshape(-1, order="F")`` must have ``nnz_in(i)`` entries: dense inputs)
    and returns the output buffers, flat (column-major), overwritten by the next call;
    :meth:`evaluate` skips the copies for a caller that writes into :attr:`args` itself.
    """

    def __init__(self, fun: ca.Function):
        for i in range(fun.n_in()):
            if not fun.sparsity_in(i).is_dense():
                raise ValueError(f"BufferedFunction needs dense inputs; input {i} of {fun.name()} is sparse")
        self.fun = fun
        self._buf, self._eval = fun.buffer()
        self.args = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
        self.res = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *args):
        if len(args) != len(self.args):
            raise ValueError(f"{self.fun.name()} takes {len(self.args)} inputs, got {len(args)}")
        for dst, a in zip(self.args, args):
            dst[:] = np.asarray(a, dtype=float).reshape(-1, order="F")
        self._eval()
        return self.res

    def evaluate(self):
        """Evaluate on the current contents of :attr:`args` (filled in place by the caller,
        column-major): the cheapest call; returns :attr:`res`."""
        self._eval()
        return self.res

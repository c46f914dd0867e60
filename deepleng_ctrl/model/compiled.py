"""Compiled CasADi Functions: C code generation with a cached shared library, and a
zero-conversion evaluator (what a hot loop needs from a CasADi Function).

Shared by the controllers (:mod:`deepleng_ctrl.control.nmpc_model`, which re-exports both
names) and the estimator (:mod:`deepleng_ctrl.estimation.compiled`), which must not import
``control`` (the data flows one way: model -> planning -> estimation -> control).
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["BufferedFunction", "LEVELS", "compile_function", "host_fingerprint"]

_CC_FLAGS = ("-shared", "-fPIC")
#: The optimization levels a caller may ask for (``level`` of :func:`compile_function`).
LEVELS = ("-O0", "-O1", "-O2", "-O3", "-Os")
#: Tuned for the host CPU first: the NMPC's 20 intervals in 1.05 ms of thread time instead of
#: 1.18 ms at plain -O1 on this machine's AMD EPYC (after warm-up; -O3 -march=native 0.83 ms
#: at 3.5x the compile time, not taken; docs/control.md); the portable flags if the
#: compiler refuses it.
_NATIVE_FLAGS = ("-march=native",)


def _cache_dir() -> Path:
    base = os.environ.get("DEEPLENG_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME") or
                                                             os.path.expanduser("~/.cache"), "deepleng_ctrl")
    return Path(base) / "casadi"


@functools.lru_cache(maxsize=1)
def host_fingerprint() -> str:
    """The CPU this process runs on (architecture, model name and feature flags on Linux):
    part of a native build's cache key, so that a cache directory shared between machines
    (a cluster's common home) never hands one CPU a library built for another's instructions."""
    parts = [platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                key = line.split(":", 1)[0].strip()
                if key in ("model name", "flags", "Features", "CPU part"):
                    parts.append(line.strip())
                if line.strip() == "":  # the first processor's block is enough
                    break
    except OSError:
        pass
    return "\n".join(parts)


def _flag_sets(level: str = "-O1") -> list[tuple[tuple[str, ...], str]]:
    """``(flags, cache-key text)`` in the order to try: ``$DEEPLENG_CFLAGS`` alone if set (split
    like a shell, replacing ``level`` too; e.g. ``"-O1"`` for a build that runs on any CPU of the
    architecture), else ``level`` tuned for the host (keyed by :func:`host_fingerprint`), then
    ``level`` portable."""
    if level not in LEVELS:
        raise ValueError(f"compile_function: level must be one of {LEVELS}, got {level!r}")
    custom = os.environ.get("DEEPLENG_CFLAGS")
    arch = "\n" + platform.machine()  # every build is one architecture's, even a portable one
    if custom is not None:
        flags = (*shlex.split(custom), *_CC_FLAGS)
        key = " ".join(flags) + ("\n" + host_fingerprint() if "native" in custom else arch)
        return [(flags, key)]
    native = (level, *_NATIVE_FLAGS, *_CC_FLAGS)
    portable = (level, *_CC_FLAGS)
    return [(native, " ".join(native) + "\n" + host_fingerprint()), (portable, " ".join(portable) + arch)]


def compile_function(fun: ca.Function, cache_dir=None, *, level: str = "-O1") -> ca.Function:
    """``fun`` compiled to C (CasADi code generation, ``cc <level> -march=native``) and loaded
    as an external.

    The shared library is cached under ``cache_dir`` (default ``$DEEPLENG_CACHE/casadi`` or
    ``~/.cache/deepleng_ctrl/casadi``) by the SHA-256 of the generated source, the flags, the
    architecture and, for a native build, the host CPU (:func:`host_fingerprint`), written
    atomically (compile to a temporary name, then rename), so a vehicle with other numbers gets
    another file and concurrent processes never load a half-written one; a cached file that
    cannot be loaded (damaged, or not a library) is removed and built again.
    ``$DEEPLENG_CFLAGS`` replaces the optimization flags, ``level`` included (``-shared
    -fPIC`` are always added); without it a compiler that rejects ``-march=native`` gets the
    portable ``level``.  Measured
    (bench/bench_nmpc.py): the interval Function of the default vehicle has ~167k SX
    instructions; CasADi's SX virtual machine evaluates 20 of them in ~22 ms, the ``-O1``
    code in ~1.2 ms, ``-O1 -march=native`` in ~1.05 ms (thread time, after the first few
    hundred calls of a process, which are 2-3x slower); compiling takes 16-20 s once.
    ``level="-O2"`` (what the NMPC's interval Function uses) evaluates them in ~0.88 ms and
    compiles in ~55 s; its results differ from ``-O1``'s in the last bits (4e-12 at most on the interval's outputs:
    gcc contracts a * b + c into fused multiply-adds from -O2 on).  Raises ValueError for a
    ``level`` not in :data:`LEVELS`, RuntimeError with the compiler's output if no C compiler
    is found or every flag set fails.
    """
    flag_sets = _flag_sets(level)  # a bad level is refused before the code generation
    name = fun.name()
    cg = ca.CodeGenerator(name, {"with_header": False})
    cg.add(fun)
    src = cg.dump()
    root = Path(cache_dir) if cache_dir is not None else _cache_dir()
    errors = []
    for flags, key in flag_sets:
        lib = root / f"{name}_{hashlib.sha256((src + key).encode()).hexdigest()[:20]}.so"
        if lib.exists():
            try:
                return ca.external(name, str(lib))
            except RuntimeError:  # a damaged or foreign file under our name: built again, once
                lib.unlink(missing_ok=True)
        err = _build_library(src, name, flags, lib)
        if err is None:
            return ca.external(name, str(lib))
        errors.append(err)
    raise RuntimeError("compile_function: " + "; ".join(errors))


def _build_library(src: str, name: str, flags, lib: Path) -> str | None:
    """Compile ``src`` into ``lib`` (atomically); None on success, else the compiler's error."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("compile_function: no C compiler (cc/gcc) found; set CC")
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        c_file = Path(tmp) / f"{name}.c"
        c_file.write_text(src)
        out = Path(tmp) / lib.name
        proc = subprocess.run([cc, *flags, "-o", str(out), str(c_file), "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            return f"{cc} {' '.join(flags)} failed ({proc.returncode}): {proc.stderr[-2000:]}"
        os.replace(out, lib)
    return None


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

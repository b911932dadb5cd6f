"""Compile CasADi functions to C once, cache the shared object, call it with little overhead.

The cache key covers everything that shapes the generated code (the caller's settings
digest, the CasADi version, the compiler flags and the machine), so a second start with
the same settings loads the library in milliseconds. Builds are serialised with a file
lock, written to a temporary name and renamed, so parallel processes (benchmark workers,
test sessions) never load a half-written library.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)

CFLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fPIC", "-shared")
_casadi_int = ctypes.c_longlong


class CodegenError(RuntimeError):
    """Generating or compiling C for a CasADi function failed.

    Attributes
    ----------
    name : the function's name.
    stage : "generate", "compile" or "load".
    detail : the compiler's or loader's message.
    """

    def __init__(self, name: str, stage: str, detail: str) -> None:
        super().__init__(f"could not {stage} generated code for {name!r}: {detail}")
        self.name, self.stage, self.detail = name, stage, detail


def default_cache_dir() -> Path:
    """``$RNAV_CACHE_DIR``, else ``$XDG_CACHE_HOME/rnav``, else ``~/.cache/rnav``."""
    if os.environ.get("RNAV_CACHE_DIR"):
        return Path(os.environ["RNAV_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rnav"


def cache_key(name: str, source: str) -> str:
    """A short hash of what determines the compiled artefact: the C source itself, the flags, the CPU."""
    h = hashlib.sha256()
    for part in (name, source, str(ca.CasadiMeta.version()), " ".join(CFLAGS), platform.machine(), _cpu_model()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:16]


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name") or line.startswith("Model"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def compile_function(fn: ca.Function, cache_dir: Path | None = None, extra_link: Sequence[str] = ()) -> Path:
    """Generate C for ``fn`` and compile it to a shared object, or reuse the cached one.

    The cache is keyed by the generated source, so any change of settings or of the
    formulation gives a new artefact. Returns the path of the ``.so``; raises
    :class:`CodegenError` if generation or compilation fails.
    """
    cache_dir = (cache_dir or default_cache_dir()) / "codegen"
    cache_dir.mkdir(parents=True, exist_ok=True)
    c_name = f"{fn.name()}.c"
    try:
        gen = ca.CodeGenerator(c_name, {"with_header": False, "casadi_int": "long long int"})
        gen.add(fn)
        source = gen.dump()
    except RuntimeError as e:
        raise CodegenError(fn.name(), "generate", str(e)) from e
    key = cache_key(fn.name(), source)
    so_path = cache_dir / f"{fn.name()}_{key}.so"
    if so_path.exists():
        return so_path
    lock_path = cache_dir / f"{fn.name()}_{key}.lock"
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if so_path.exists():  # another process built it while we waited
            return so_path
        cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
        if cc is None:
            raise CodegenError(fn.name(), "compile", "no C compiler found (install gcc)")
        with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
            Path(tmp, c_name).write_text(source)
            tmp_so = Path(tmp) / "out.so"
            cmd = [cc, *CFLAGS, os.path.join(tmp, c_name), "-o", str(tmp_so), *extra_link, "-lm"]
            t0 = time.perf_counter()
            log.info("compiling %s (first start with these settings; cached afterwards)", fn.name())
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                raise CodegenError(fn.name(), "compile", proc.stderr[-2000:])
            log.info("compiled %s in %.1f s", fn.name(), time.perf_counter() - t0)
            os.replace(tmp_so, so_path)
    return so_path


@dataclass
class _Slot:
    shape: tuple[int, ...]
    size: int


class CompiledFunction:
    """Calls a CasADi-generated function in a shared object through ctypes.

    Every input and output must be dense. Inputs are copied into preallocated
    buffers; outputs are preallocated arrays that each call overwrites, so copy what
    you keep. Matrices are column-major, as CasADi stores them.
    """

    def __init__(self, so_path: Path, fn: ca.Function) -> None:
        self.name = fn.name()
        try:
            # PyDLL keeps the GIL through the call (CDLL releases it): a control step must
            # not wait for it back from perception's threads (see condensing.condense).
            self._lib = ctypes.PyDLL(str(so_path))
            self._f = getattr(self._lib, self.name)
        except (OSError, AttributeError) as e:
            raise CodegenError(self.name, "load", str(e)) from e
        self._f.restype = ctypes.c_int
        work = getattr(self._lib, f"{self.name}_work")
        sz = [_casadi_int() for _ in range(4)]
        work(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise CodegenError(self.name, "load", f"input {fn.name_in(i)} is not dense")
        for i in range(fn.n_out()):
            if not fn.sparsity_out(i).is_dense():
                raise CodegenError(self.name, "load", f"output {fn.name_out(i)} is not dense")
        self.inputs = [np.zeros(fn.size_in(i), order="F") for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.size_out(i), order="F") for i in range(fn.n_out())]
        self._arg = (ctypes.c_void_p * max(n_arg, 1))()
        self._res = (ctypes.c_void_p * max(n_res, 1))()
        for i, a in enumerate(self.inputs):
            self._arg[i] = a.ctypes.data
        for i, r in enumerate(self.outputs):
            self._res[i] = r.ctypes.data
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1), dtype=np.float64)
        self._iw_p = self._iw.ctypes.data_as(ctypes.c_void_p)
        self._w_p = self._w.ctypes.data_as(ctypes.c_void_p)

    def __call__(self) -> int:
        """Evaluate with the current contents of :attr:`inputs`; returns the C status (0 = ok)."""
        return int(self._f(self._arg, self._res, self._iw_p, self._w_p, 0))


class InterpretedFunction:
    """The same calling convention as :class:`CompiledFunction`, evaluated by CasADi's VM."""

    def __init__(self, fn: ca.Function) -> None:
        self.name = fn.name()
        self._fn = fn
        self.inputs = [np.zeros(fn.size_in(i), order="F") for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.size_out(i), order="F") for i in range(fn.n_out())]

    def __call__(self) -> int:
        res = self._fn.call([ca.DM(a) for a in self.inputs])
        for out, r in zip(self.outputs, res, strict=True):
            out[...] = np.asarray(r.full()).reshape(out.shape, order="F")
        return 0

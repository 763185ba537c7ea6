"""The project's C loops, compiled on first use with the system's C compiler and called through ctypes.

Two libraries: :func:`rnn_kernels` (``rnn_kernels.c``, the GRU and LSTM scans) and :func:`pf_kernels`
(``pf_kernels.c``, the particle filter's steps); both include ``kernels_common.h``. Each returns the loaded library,
or None where it cannot be had: no C compiler (``$CC``, else
``cc``, ``gcc`` or ``clang`` on the ``PATH``), a failed build, or ``DPFRL_NATIVE=0`` in the environment. Callers
keep a pure-Python path for None, so the package needs no compiler; with one, the first call builds the library
once (under a second) into ``$DPFRL_CACHE_DIR`` (default ``~/.cache/dpfrl``), named by a hash of the sources, the
flags, the compiler and the CPU, so a changed source or another machine gets its own build.

The build uses ``-O3 -march=native -fno-trapping-math`` (vectorised loops for this CPU; no floating-point
exceptions are relied on; no ``-ffast-math``, so IEEE arithmetic and NaNs are kept).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

__all__ = ["as_pointer", "pf_kernels", "rnn_kernels"]

HERE = Path(__file__).parent
SOURCE = HERE / "rnn_kernels.c"
HEADER = HERE / "kernels_common.h"
FLAGS = ("-O3", "-march=native", "-fno-trapping-math", "-shared", "-fPIC")


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def _cpu_signature() -> str:
    """The CPU's model and feature flags (Linux), else the platform's processor string."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    keep = [line for line in lines if line.startswith(("model name", "flags", "Features"))]
    return "\n".join(dict.fromkeys(keep))


def _cache_dir() -> Path:
    return Path(os.environ.get("DPFRL_CACHE_DIR") or Path.home() / ".cache" / "dpfrl")


def _build(compiler: str, source: Path = SOURCE) -> Path | None:
    """The shared library built from ``source`` (with :data:`HEADER`) in the cache, or None if the build fails."""
    key = hashlib.sha256(b"\0".join([source.read_bytes(), HEADER.read_bytes(), " ".join(FLAGS).encode(), compiler.encode(),
                                     _cpu_signature().encode(), platform.machine().encode()])).hexdigest()[:16]
    target = _cache_dir() / f"{source.stem}-{key}.so"
    if target.exists():
        return target
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            built = Path(tmp) / target.name
            subprocess.run([compiler, *FLAGS, str(source), "-o", str(built), "-lm"], check=True,
                           capture_output=True, timeout=120)
            os.replace(built, target)  # atomic: a concurrent build finds a whole file or none
    except (OSError, subprocess.SubprocessError):
        return None
    return target


def _load(source: Path) -> ctypes.CDLL | None:
    if os.environ.get("DPFRL_NATIVE", "1") == "0":
        return None
    compiler = _compiler()
    path = _build(compiler, source) if compiler else None
    if path is None:
        return None
    try:
        return ctypes.CDLL(str(path))
    except OSError:
        return None


@functools.cache
def rnn_kernels() -> ctypes.CDLL | None:
    """The compiled ``rnn_kernels.c``, or None (module docstring)."""
    return _load(SOURCE)


@functools.cache
def pf_kernels() -> ctypes.CDLL | None:
    """The compiled ``pf_kernels.c``, or None (module docstring)."""
    return _load(HERE / "pf_kernels.c")


def as_pointer(t: torch.Tensor) -> ctypes.c_void_p:
    """The address of a contiguous tensor's data, for a C call; the tensor must outlive the call."""
    return ctypes.c_void_p(t.data_ptr())

"""A compiled belief step: ``torch.compile`` of one particle-filter update, where a compiler is available.

A belief step of a small policy (K = 16 particles of H = 64 on CartPole) is some 60 tensor operators forward and
100 backward on tensors of a few thousand numbers, so its cost is the per-operator dispatch of torch and autograd,
not arithmetic. Compiled, the elementwise operators between the matmuls fuse into a few generated kernels (C++ on a
CPU, which needs a C++ compiler on PATH; Triton on CUDA), forward and backward. The compiled step computes the same
function; its sums can round differently (the equivalence is tested within float rounding).

``BELIEF_COMPILE`` are the values of ``model.belief.compile``: ``off`` (eager, the default), ``on`` (compile, and
fail in one line where no compiler is found) and ``auto`` (compile where a compiler is found, else eager).
"""

from __future__ import annotations

import importlib.util
import shutil
from collections.abc import Callable
from typing import TypeVar

import torch

__all__ = ["BELIEF_COMPILE", "compile_function", "compile_refusal", "compiler_missing"]

BELIEF_COMPILE = ("off", "on", "auto")
"""The choices of ``model.belief.compile``."""

F = TypeVar("F", bound=Callable)


def compiler_missing(device: torch.device | str) -> str | None:
    """Why ``torch.compile`` cannot generate kernels for ``device`` here (one clause), or None when it can."""
    kind = torch.device(device).type
    if kind == "cpu":
        if not any(shutil.which(name) for name in ("g++", "c++", "clang++")):
            return "compiling on a CPU needs a C++ compiler (g++, c++ or clang++) on PATH, and none was found"
        return None
    if kind == "cuda":
        return None if importlib.util.find_spec("triton") else "compiling on CUDA needs the triton package"
    return f"compiling is supported on cpu and cuda only, not {kind}"


def compile_refusal(device: torch.device | str) -> str:
    """The one-line error for ``model.belief.compile=on`` where ``device`` has no compiler."""
    return (f"model.belief.compile=on: {compiler_missing(device)}; install one or set model.belief.compile=auto "
            "(eager where none is found) or off")


def compile_function(fn: F) -> F:
    """``fn`` compiled by ``torch.compile`` (inductor), one graph per input shape (``dynamic=False``), so that the
    kernels a shape runs do not depend on the order in which shapes were first met (a resumed run runs the
    kernels the uninterrupted one ran)."""
    return torch.compile(fn, dynamic=False)  # type: ignore[return-value]

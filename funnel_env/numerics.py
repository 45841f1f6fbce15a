"""Pinned numerics: the CPU code paths of the numeric libraries fixed, so results match on any x86-64 CPU.

The libraries funnel-arm computes with choose their kernels by the CPU they find, and those kernels round
differently: MKL (torch's matrix products), ATen's own vectorised kernels, oneDNN, numpy's SIMD dispatch,
OpenBLAS (numpy's, scipy's and CasADi's) and the machine code numba emits. :func:`pin` sets, in
``os.environ``, the variables that make each of them take the same path on every x86-64 CPU:

============================ ============== =====================================================
variable                     value          effect
============================ ============== =====================================================
``MKL_CBWR``                 ``COMPATIBLE`` MKL's conditional numerical reproducibility branch
``MKL_NUM_THREADS``          ``1``          a fixed thread count (CBWR needs one)
``ATEN_CPU_CAPABILITY``      ``default``    ATen's kernels without AVX2 / AVX-512
``ONEDNN_MAX_CPU_ISA``       ``SSE41``      oneDNN capped (also as ``DNNL_MAX_CPU_ISA``)
``OPENBLAS_CORETYPE``        ``Prescott``   OpenBLAS's generic x86-64 kernels
``NPY_DISABLE_CPU_FEATURES`` see below      numpy's dispatched SIMD loops beyond its baseline off
``NUMBA_CPU_NAME``           ``generic``    numba's code for a generic CPU (no host features)
============================ ============== =====================================================

The values replace whatever the environment holds. ``NPY_DISABLE_CPU_FEATURES`` lists the features that
numpy dispatches at run time above its baseline (the baseline itself cannot be disabled), taken from
numpy's version without importing it: ``X86_V3 X86_V4 AVX512_ICL AVX512_SPR`` from numpy 2.4 on (accepted
on any CPU), and for older numpy the dispatched features that this CPU has (read from ``/proc/cpuinfo``;
numpy warns about others). The x86-specific variables are set on x86-64 only.

These variables are read once, when each library loads, so :func:`pin` must run before numpy, torch and
numba are imported. ``import funnel_env`` calls it as its first statement, so every ``funnel-arm``
command, ``python -m funnel_arm`` and the benchmarks are pinned. A library that was already imported
keeps its native code paths: :func:`status` then names it, and :func:`pin` with ``warn=True`` (which
the command line calls) warns. In a notebook, import ``funnel_env`` before numpy and torch (or set the
variables of :func:`pinned_environment` in the shell).

``FUNNEL_ARM_NATIVE_MATH=1`` opts out: nothing is set, every library takes its fastest path for this CPU,
and the command line marks the results (a line on stderr and ``numerics.json`` in ``--out``).

Standard library only (importing this module loads none of the numeric libraries).
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import sys
import warnings
from typing import Any

__all__ = ["NATIVE_ENV", "NUMERICS_FILE", "is_native", "pinned_environment", "pin", "status", "describe"]

NATIVE_ENV = "FUNNEL_ARM_NATIVE_MATH"
"""Environment variable: ``1`` keeps the native CPU code paths (results may differ between CPUs)."""

NUMERICS_FILE = "numerics.json"
"""The file that marks a command's results made without pinned numerics (its ``status()``, as JSON); every
command that stages its output directory counts it among its outputs."""

_X86 = platform.machine().lower() in ("x86_64", "amd64", "x64")

_COMMON = {
    "MKL_CBWR": "COMPATIBLE",
    "MKL_NUM_THREADS": "1",
    "ATEN_CPU_CAPABILITY": "default",
    "NUMBA_CPU_NAME": "generic",
}
_X86_ONLY = {"ONEDNN_MAX_CPU_ISA": "SSE41", "DNNL_MAX_CPU_ISA": "SSE41", "OPENBLAS_CORETYPE": "Prescott"}

# numpy < 2.4: the features it dispatches above its x86-64 baseline (SSE SSE2 SSE3), with the
# /proc/cpuinfo flags that each needs.
_OLD_NUMPY_DISPATCH = {
    "SSSE3": ("ssse3",),
    "SSE41": ("sse4_1",),
    "POPCNT": ("popcnt",),
    "SSE42": ("sse4_2",),
    "AVX": ("avx",),
    "F16C": ("f16c",),
    "FMA3": ("fma",),
    "AVX2": ("avx2",),
    "AVX512F": ("avx512f",),
    "AVX512CD": ("avx512cd",),
    "AVX512_KNL": ("avx512er", "avx512pf"),
    "AVX512_KNM": ("avx512_4fmaps", "avx512_4vnniw"),
    "AVX512_SKX": ("avx512bw", "avx512dq", "avx512vl"),
    "AVX512_CLX": ("avx512_vnni",),
    "AVX512_CNL": ("avx512vbmi", "avx512ifma"),
    "AVX512_ICL": ("avx512_vbmi2", "avx512_bitalg", "avx512_vpopcntdq"),
    "AVX512_SPR": ("avx512_fp16",),
}
_NEW_NUMPY_DISPATCH = ("X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR")

_state: dict[str, Any] = {"pinned": False, "loaded_before": ()}


def is_native() -> bool:
    """True if :data:`NATIVE_ENV` asks for the native code paths (``1``, ``true``, ``yes`` or ``on``)."""
    return os.environ.get(NATIVE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def _numpy_version() -> tuple[int, int] | None:
    try:
        major, minor = importlib.metadata.version("numpy").split(".")[:2]
        return int(major), int("".join(c for c in minor if c.isdigit()) or 0)
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return None


def _cpu_flags() -> set[str] | None:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return None


def _numpy_disabled() -> str | None:
    """The value of ``NPY_DISABLE_CPU_FEATURES`` (None: leave numpy's dispatch as it is)."""
    version = _numpy_version()
    if not _X86 or version is None:
        return None
    if version >= (2, 4):
        return " ".join(_NEW_NUMPY_DISPATCH)
    flags = _cpu_flags()
    if flags is None:  # no /proc/cpuinfo: an unsupported name would only warn, but do not guess
        return None
    return " ".join(name for name, need in _OLD_NUMPY_DISPATCH.items() if all(f in flags for f in need))


def pinned_environment() -> dict[str, str]:
    """The variables :func:`pin` sets on this machine, and their values.

    Returns
    -------
    dict of str to str
        Variable name -> value (the x86-specific ones only on x86-64).
    """
    env = dict(_COMMON)
    if _X86:
        env.update(_X86_ONLY)
    npy = _numpy_disabled()
    if npy:
        env["NPY_DISABLE_CPU_FEATURES"] = npy
    return env


_WATCHED = ("numpy", "torch", "numba", "scipy", "casadi")


def pin(warn: bool = False) -> bool:
    """Pin the CPU code paths (unless :data:`NATIVE_ENV` opts out): set :func:`pinned_environment`.

    Setting the variables twice is harmless; child processes (workers) inherit them.

    Parameters
    ----------
    warn : bool
        Warn (``RuntimeWarning``) if a numeric library was imported before the first call, so that it
        keeps its native code paths.

    Returns
    -------
    bool
        True if the numerics are pinned for every library (none was loaded before the first call and
        there is no opt-out).
    """
    if is_native():
        return False
    if not _state["pinned"]:
        # a library imported before (a module set to None in sys.modules blocks its import: not loaded)
        _state["loaded_before"] = tuple(m for m in _WATCHED if sys.modules.get(m) is not None)
        _state["pinned"] = True
    os.environ.update(pinned_environment())
    loaded = _state["loaded_before"]
    if loaded and warn:
        warnings.warn(
            f"funnel_env.numerics: {', '.join(loaded)} imported before funnel_env, so its CPU code paths stay "
            f"native and results may differ in the last digits on another CPU; import funnel_env first, or set "
            f"{NATIVE_ENV}=1 to accept native math",
            RuntimeWarning,
            stacklevel=2,
        )
    return not loaded


def status() -> dict[str, Any]:
    """How this process computes: ``pinned``, ``native`` (the opt-out) or ``partial``, with the details.

    Returns
    -------
    dict
        ``numerics`` (``"pinned"``, ``"native"`` or ``"partial"``), ``native_libraries`` (those imported
        before :func:`pin`, or every one under the opt-out), and the values in effect where the loaded
        libraries can tell them (``aten_cpu_capability``, ``numpy_dispatch_enabled``, ``numba_cpu_name``).
    """
    out: dict[str, Any] = {}
    if is_native():
        out["numerics"], out["native_libraries"] = "native", list(_WATCHED)
    elif not _state["pinned"]:
        out["numerics"], out["native_libraries"] = "partial", list(_WATCHED)
    else:
        loaded = list(_state["loaded_before"])
        out["numerics"], out["native_libraries"] = ("partial" if loaded else "pinned"), loaded
    torch = sys.modules.get("torch")
    if torch is not None:
        out["aten_cpu_capability"] = str(torch.backends.cpu.get_cpu_capability())
    np_core = sys.modules.get("numpy._core._multiarray_umath") or sys.modules.get("numpy.core._multiarray_umath")
    if np_core is not None:
        feats, dispatch = np_core.__cpu_features__, np_core.__cpu_dispatch__
        out["numpy_dispatch_enabled"] = [f for f in dispatch if feats.get(f)]
    numba_config = sys.modules.get("numba.core.config")
    if numba_config is not None:
        out["numba_cpu_name"] = numba_config.CPU_NAME
    out["environment"] = {k: os.environ.get(k) for k in pinned_environment()}
    return out


def describe() -> str:
    """One line for a report header: ``numerics: pinned`` or why not (the opt-out, the libraries loaded first)."""
    st = status()
    if st["numerics"] == "pinned":
        return "numerics: pinned (the same CPU code paths on every x86-64 CPU)"
    if st["numerics"] == "native":
        return f"numerics: native ({NATIVE_ENV}=1; results may differ in the last digits on another CPU)"
    return (
        f"numerics: partial ({', '.join(st['native_libraries'])} loaded before funnel_env; results may differ "
        "in the last digits on another CPU)"
    )

"""What a recorded result depends on: library versions and the CPU's numeric paths (datasets, pools, reports).

A rate (p, its interval) is portable; a single episode of a chaotic simulator is not: the humanoid
amplifies the last bit of any floating-point difference, and the CPU decides which kernels numpy,
OpenBLAS and torch run (AVX-512 against AVX2, fused multiply-add or not). So everything advgym
writes records :func:`build` beside it, and a replay compares it with the build it runs on
(:func:`build_differences`): exact replay is promised on the same build only.

Example:
    >>> from advgym.common.versions import build, build_differences, versions
    >>> sorted(versions(("advgym", "numpy")))
    ['advgym', 'numpy']
    >>> here = build()
    >>> build_differences(here, here)
    []
    >>> elsewhere = "AVX2" if here["cpu"]["torch_capability"] == "AVX512" else "AVX512"  # not what this CPU has
    >>> build_differences({**here, "cpu": {**here["cpu"], "torch_capability": elsewhere}}, here)[0].startswith("torch")
    True

"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

LIBRARIES = ("advgym", "stable_baselines3", "gymnasium", "torch", "numpy", "mujoco", "highway_env")
"""advgym and the libraries whose behaviour training data and evaluations depend on (import names)."""

_DISTRIBUTIONS = {"stable_baselines3": "stable-baselines3", "highway_env": "highway-env"}
"""Import name -> distribution name, where they differ."""


def _version(name: str) -> str:
    """The installed version of ``name`` without importing it (highway-env imports pygame), else its ``__version__``."""
    try:
        return importlib.metadata.version(_DISTRIBUTIONS.get(name, name))
    except importlib.metadata.PackageNotFoundError:
        pass
    try:
        return str(importlib.import_module(name).__version__)
    except ImportError:
        return "not installed"


def versions(libraries: Sequence[str] = LIBRARIES, *, python: bool = False) -> dict[str, str]:
    """``{import name: version}`` of ``libraries`` ("not installed" if absent), after Python's with ``python``."""
    found = {"python": platform.python_version()} if python else {}
    for name in libraries:
        found[name] = _version(name)
    return found


def _cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else what :mod:`platform` says)."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def numpy_dispatch_targets() -> list[str]:
    """Every SIMD target this numpy build can dispatch to, on any CPU (``X86_V3 X86_V4 AVX512_ICL …`` on x86-64).

    ``NPY_DISABLE_CPU_FEATURES`` set to all of them runs numpy's baseline kernels only; a list written by hand
    would miss the targets of a CPU it did not foresee (AVX-512 ones where the writer had AVX2).
    """
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_dispatch__  # type: ignore[no-redef]
    return list(__cpu_dispatch__)


def _numpy_simd() -> list[str]:
    """The SIMD extensions numpy dispatches to on this CPU (after ``NPY_DISABLE_CPU_FEATURES``)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_features__  # type: ignore[no-redef]
    return [name for name in numpy_dispatch_targets() if __cpu_features__.get(name)]


def _torch_capability() -> str:
    """Torch's CPU kernel level (``ATEN_CPU_CAPABILITY`` lowers it); "not installed" without torch."""
    try:
        import torch
    except ImportError:
        return "not installed"
    return str(torch.backends.cpu.get_cpu_capability())


NUMERIC_ENVIRONMENT = ("MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "ATEN_CPU_CAPABILITY", "NPY_DISABLE_CPU_FEATURES",
                       "OPENBLAS_CORETYPE")  # fmt: skip
"""Environment variables that choose other kernels (MKL's reproducible mode changes the policy's actions)."""


def build() -> dict[str, Any]:
    """The build a result was produced on: library versions, and the CPU with the kernels numpy and torch chose.

    Returns:
        ``{"versions": {...}, "cpu": {"model", "machine", "torch_capability", "numpy_simd"}, "platform",
        "environment"}`` (the :data:`NUMERIC_ENVIRONMENT` variables that are set): plain JSON values, recorded
        in pools, datasets, ``report.json`` and ``failures.csv``.
    """
    return {
        "versions": versions(python=True),
        "cpu": {
            "model": _cpu_model(),
            "machine": platform.machine(),
            "torch_capability": _torch_capability(),
            "numpy_simd": _numpy_simd(),
        },
        "platform": sys.platform,
        "environment": {name: os.environ[name] for name in NUMERIC_ENVIRONMENT if name in os.environ},
    }


NUMERIC_LIBRARIES = ("numpy", "torch", "mujoco", "highway_env", "gymnasium", "stable_baselines3", "python")
"""The versions that can change an episode's floating-point path (advgym's own version is compared by code)."""


def build_differences(recorded: dict[str, Any] | None, current: dict[str, Any]) -> list[str]:
    """What differs between a recorded :func:`build` and ``current`` that can change an episode, as short phrases.

    An empty list means the same build: an episode recorded there replays bit for bit here. A
    recording without a build (older files) gives one phrase saying so.
    """
    if not isinstance(recorded, dict) or not isinstance(recorded.get("cpu"), dict):
        return ["the recording does not say which build made it"]
    differences = []
    old_cpu, new_cpu = recorded["cpu"], current["cpu"]
    if old_cpu.get("torch_capability") != new_cpu.get("torch_capability"):
        differences.append(f"torch kernels {old_cpu.get('torch_capability')} -> {new_cpu.get('torch_capability')}")
    if list(old_cpu.get("numpy_simd") or []) != list(new_cpu.get("numpy_simd") or []):
        old_simd, new_simd = "+".join(old_cpu.get("numpy_simd") or []), "+".join(new_cpu.get("numpy_simd") or [])
        differences.append(f"numpy SIMD {old_simd or 'baseline'} -> {new_simd or 'baseline'}")
    if old_cpu.get("model") != new_cpu.get("model"):
        differences.append(f"CPU {old_cpu.get('model')!r} -> {new_cpu.get('model')!r}")
    if old_cpu.get("machine") != new_cpu.get("machine"):
        differences.append(f"machine {old_cpu.get('machine')} -> {new_cpu.get('machine')}")
    if recorded.get("platform") != current.get("platform"):
        differences.append(f"platform {recorded.get('platform')} -> {current.get('platform')}")
    old_environment, new_environment = recorded.get("environment") or {}, current.get("environment") or {}
    for name in NUMERIC_ENVIRONMENT:
        if old_environment.get(name) != new_environment.get(name):
            differences.append(f"{name} {old_environment.get(name, 'unset')} -> {new_environment.get(name, 'unset')}")
    old_versions, new_versions = recorded.get("versions") or {}, current.get("versions") or {}
    for name in NUMERIC_LIBRARIES:
        if old_versions.get(name) != new_versions.get(name):
            differences.append(f"{name} {old_versions.get(name)} -> {new_versions.get(name)}")
    return differences

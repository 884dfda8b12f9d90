"""The module paths of advgym 0.1's flat layout, kept for one release with a :class:`DeprecationWarning`.

advgym's modules live in subpackages by pipeline stage (``advgym.engine.rollout``,
``advgym.estimation.estimators``, …). An import of an old path (``import advgym.estimators``,
``from advgym.avf_model import AVF``) still works: :class:`MovedModuleFinder`, installed on
:data:`sys.meta_path` by ``import advgym``, answers it with the module at the new path itself (the
same module object, so the same classes and functions) and warns once per path. Three old modules
share their name with the subpackage that now holds them (``advgym.avf``, ``advgym.evaluation``,
``advgym.report``): their names are served by :func:`moved_attribute`, which each of those
packages uses as its module ``__getattr__``.

This module imports nothing of advgym at import time, so every layer may use it.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings
from collections.abc import Sequence
from typing import Any

MOVED_MODULES: dict[str, str] = {
    "advgym.hashing": "advgym.common.hashing",
    "advgym.versions": "advgym.common.versions",
    "advgym.output_lock": "advgym.common.output_lock",
    "advgym.parent_death": "advgym.common.parent_death",
    "advgym.envs": "advgym.engine.envs",
    "advgym.episode": "advgym.engine.episode",
    "advgym.policies": "advgym.engine.policies",
    "advgym.rollout": "advgym.engine.rollout",
    "advgym.ray_backend": "advgym.engine.ray_backend",
    "advgym.episode_log": "advgym.engine.episode_log",
    "advgym.sampling": "advgym.engine.sampling",
    "advgym.replay": "advgym.engine.replay",
    "advgym.theta": "advgym.data.theta",
    "advgym.dataset": "advgym.data.dataset",
    "advgym.callbacks": "advgym.data.callbacks",
    "advgym.checkpoints": "advgym.data.checkpoints",
    "advgym.continuation": "advgym.data.continuation",
    "advgym.zoo": "advgym.data.zoo",
    "advgym.rundir": "advgym.data.rundir",
    "advgym.avf_model": "advgym.avf.model",
    "advgym.avf_networks": "advgym.avf.networks",
    "advgym.avf_cache": "advgym.avf.cache",
    "advgym.avf_quality": "advgym.avf.quality",
    "advgym.adversaries": "advgym.search.adversaries",
    "advgym.bounds": "advgym.estimation.bounds",
    "advgym.estimates": "advgym.estimation.estimates",
    "advgym.anytime": "advgym.estimation.anytime",
    "advgym.estimators": "advgym.estimation.estimators",
    "advgym.cells": "advgym.estimation.cells",
    "advgym.stratified": "advgym.estimation.stratified",
    "advgym.selection": "advgym.estimation.selection",
    "advgym.curriculum": "advgym.hardening.curriculum",
    "advgym.report_html": "advgym.report.html",
    "advgym.plots": "advgym.report.plots",
    "advgym.video": "advgym.report.video",
    "advgym.components": "advgym.report.components",
    "advgym.failure_modes": "advgym.report.failure_modes",
    "advgym.risk_curve": "advgym.report.risk_curve",
}
"""Old module path -> the module that now holds it."""

MOVED_PACKAGE_NAMES: dict[str, Sequence[str]] = {
    "advgym.avf": ("advgym.avf.trainer",),
    "advgym.evaluation": (
        "advgym.evaluation.pipeline",
        "advgym.evaluation.settings",
        "advgym.evaluation.result",
        "advgym.evaluation.estimate",
        "advgym.evaluation.ranking",
    ),
    "advgym.report": ("advgym.report.writer",),
}
"""Old module whose path is now a package -> the modules that hold its names."""


def _stacklevel() -> int:
    """The ``stacklevel`` that points a warning at the code that used the old path.

    That is the first frame outside this module and the packages' ``__getattr__``. :func:`warnings.warn`
    does not count the frames of the import machinery (``importlib._bootstrap``), so neither does this.
    """
    frame: types.FrameType | None = sys._getframe(2)  # the caller of _warn: stacklevel 2
    level = 2
    while frame is not None and (frame.f_code.co_filename == __file__ or frame.f_code.co_name == "__getattr__"):
        frame = frame.f_back
        while frame is not None and _internal(frame):
            frame = frame.f_back
        level += 1
    return level


def _internal(frame: types.FrameType) -> bool:
    """Whether :mod:`warnings` skips ``frame`` when it counts a ``stacklevel`` (the import machinery's frames)."""
    name = frame.f_code.co_filename
    return "importlib" in name and "_bootstrap" in name


def _warn(old: str, new: str) -> None:
    warnings.warn(
        f"{old} moved to {new}; import it from there ({old} will be removed in the next release)",
        DeprecationWarning,
        stacklevel=_stacklevel(),
    )


class _AliasLoader(importlib.abc.Loader):
    """Loads an old path as the module at its new path (``sys.modules`` then maps both to one object)."""

    def __init__(self, new: str) -> None:
        self.new = new

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType | None:
        return None  # a placeholder; exec_module swaps it for the real module

    def exec_module(self, module: types.ModuleType) -> None:
        _warn(module.__name__, self.new)
        sys.modules[module.__name__] = importlib.import_module(self.new)


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds the old flat module paths of :data:`MOVED_MODULES`."""

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: types.ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        new = MOVED_MODULES.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(new))


def install() -> None:
    """Put :class:`MovedModuleFinder` on :data:`sys.meta_path` (once per process)."""
    if not any(isinstance(finder, MovedModuleFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, MovedModuleFinder())  # before an editable install's finder of an older tree


def moved_attribute(package: str, name: str) -> Any:
    """A name of the old module ``package`` (now a package), from the module that holds it now, with a warning.

    Raises:
        AttributeError: if none of the modules that hold the old module's names has ``name``.
    """
    if not name.startswith("__"):
        for holder in MOVED_PACKAGE_NAMES.get(package, ()):
            module = importlib.import_module(holder)
            if name in vars(module):
                _warn(f"{package}.{name}", f"{holder}.{name}")
                return vars(module)[name]
    raise AttributeError(f"module {package!r} has no attribute {name!r}")

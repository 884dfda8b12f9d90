"""The library versions recorded beside every number advgym writes (datasets, AVFs, reports).

Example:
    >>> from advgym.common.versions import versions
    >>> sorted(versions(("advgym", "numpy")))
    ['advgym', 'numpy']

"""

from __future__ import annotations

import importlib
import platform
from collections.abc import Sequence

LIBRARIES = ("advgym", "stable_baselines3", "gymnasium", "torch", "numpy")
"""advgym and the libraries whose behaviour training data and evaluations depend on."""


def versions(libraries: Sequence[str] = LIBRARIES, *, python: bool = False) -> dict[str, str]:
    """``{import name: __version__}`` of each of ``libraries`` (imported if need be), after Python's with ``python``."""
    found = {"python": platform.python_version()} if python else {}
    for name in libraries:
        found[name] = str(importlib.import_module(name).__version__)
    return found

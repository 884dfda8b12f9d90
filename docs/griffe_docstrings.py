"""Griffe extension for the API reference: read advgym's docstrings as the docs site shows them.

``advgym.wrappers`` installs from the top-level ``wrappers/`` folder (``package_dir`` in
setup.cfg), where griffe, which reads the source without importing it, would not look: the
extension loads that folder and puts it under ``advgym``.

The docstrings are Google style with two habits from Sphinx that griffe would print literally:
an ``Example:`` section (griffe's Google parser names it ``Examples:``, whose ``>>>`` lines it
renders as code) and roles such as ``:class:`~advgym.estimators.Estimate``` (shown here as code:
the last name with ``~``, the full path without).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import griffe

_EXAMPLE = re.compile(r"^(\s*)Example:[ \t]*$", re.MULTILINE)
_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|obj|exc|const):`(~?)([^`]+)`")


def _role(match: re.Match[str]) -> str:
    tilde, target = match.groups()
    return f"`{target.rsplit('.', 1)[-1] if tilde else target}`"


class DocstringStyle(griffe.Extension):
    """Rewrite ``Example:`` to ``Examples:`` and Sphinx roles to code spans before parsing."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        """Adjust the docstring of every object griffe loads."""
        if obj.docstring is not None:
            text = _EXAMPLE.sub(r"\1Examples:", obj.docstring.value)
            obj.docstring.value = _ROLE.sub(_role, text)

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        """Attach ``wrappers/`` as ``advgym.wrappers`` when it is not already a folder inside advgym."""
        if pkg.name != "advgym" or isinstance(pkg.members.get("wrappers"), griffe.Module):
            return
        root = Path(str(pkg.filepath)).parent.parent
        wrappers = griffe.load(
            "wrappers",
            search_paths=[root],
            extensions=loader.extensions,
            docstring_parser=loader.docstring_parser,
            docstring_options=loader.docstring_options,
        )
        assert isinstance(wrappers, griffe.Module)
        wrappers.parent = pkg
        pkg.set_member("wrappers", wrappers)

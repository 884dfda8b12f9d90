"""MkDocs hooks: the live ``--help`` of the command-line tools, and a nav that takes new pages.

- A line ``<!-- help: advgym-evaluate -->`` (or ``advgym-replay``) in a page is replaced by that
  tool's ``--help`` text, as the installed advgym prints it, so the options page cannot drift from
  the code.
- A line ``<!-- modules: advgym.estimation -->`` in a page becomes one ``::: advgym.estimation.<module>``
  (mkdocstrings) per module file of that package, in the order its docstring names them, then the
  rest alphabetically: a module added to a package is in the API reference without editing the page.
- A page added as ``docs/guide/<topic>.md`` or ``docs/results/<topic>.md`` and not listed in
  ``mkdocs.yml``'s nav is appended to the Guides or Results section, titled by its first heading;
  one added directly under ``docs/`` goes before the API reference. List it in the nav to place it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

_MARKER = re.compile(r"^<!-- help: (advgym-evaluate|advgym-replay) -->$", re.MULTILINE)
_MODULES = re.compile(r"^<!-- modules: (advgym\.[a-z_]+) -->$", re.MULTILINE)
_ROOT = Path(__file__).resolve().parents[1]


def _help(tool: str) -> str:
    os.environ["COLUMNS"] = "100"  # argparse wraps at the terminal width: fix it for a stable page
    from advgym import cli

    parser = cli.evaluate_parser() if tool == "advgym-evaluate" else cli.replay_parser()
    return parser.format_help()


def _module_names(folder: Path) -> list[str]:
    """The modules of the package in ``folder``: as its docstring names them (the base class first), then the rest.

    A subpackage stands in the list for its own modules, in its own docstring's order.
    """
    modules = sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))
    modules += sorted(p.parent.name for p in folder.glob("*/__init__.py"))
    init = (folder / "__init__.py").read_text()
    doc = init.split('"""')[1] if init.lstrip().startswith('"""') else ""
    doc = doc.split("Modules:", 1)[-1]  # the list of modules, when the docstring has one
    named = [w for w in dict.fromkeys(["base", *re.findall(r"[a-z_]+", doc)]) if w in modules]  # the base class first
    out = []
    for m in [*named, *(m for m in modules if m not in named)]:
        sub = folder / m
        out += [f"{m}.{s}" for s in _module_names(sub)] if (sub / "__init__.py").is_file() else [m]
    return out


def _modules(package: str) -> str:
    name = package.split(".", 1)[1]
    folder = _ROOT / ("wrappers" if name == "wrappers" else f"advgym/{name}")  # package_dir in setup.cfg
    return "\n\n".join(f"::: {package}.{m}" for m in _module_names(folder))


def on_page_markdown(markdown: str, **_: Any) -> str:
    """Replace each help marker with the tool's help text, each modules marker with the package's modules."""
    markdown = _MARKER.sub(lambda m: "```text\n" + _help(m.group(1)).rstrip() + "\n```", markdown)
    return _MODULES.sub(lambda m: _modules(m.group(1)), markdown)


_SECTIONS = {"guide": "Guides", "results": "Results"}


def _paths(nav: Any) -> set[str]:
    if isinstance(nav, str):
        return {nav}
    if isinstance(nav, dict):
        return set().union(*(_paths(v) for v in nav.values()))
    if isinstance(nav, list):
        return set().union(*(_paths(v) for v in nav)) if nav else set()
    return set()


def _title(page: Path) -> str:
    for line in page.read_text().splitlines():
        if line.startswith("# "):
            return line[2:].strip()
    return page.stem.replace("-", " ").capitalize()


def on_config(config: Any, **_: Any) -> Any:
    """Append the pages under docs/, docs/guide/ and docs/results/ that the nav does not list."""
    nav = config.nav
    if not nav:
        return config
    listed = _paths(nav)
    docs = Path(config.docs_dir)
    for folder in ("", *_SECTIONS):
        for page in sorted((docs / folder).glob("*.md")):
            src = page.relative_to(docs).as_posix()
            if src in listed:
                continue
            entry = {_title(page): src}
            section = next((item for item in nav if isinstance(item, dict) and _SECTIONS.get(folder) in item), None)
            if section is not None:
                section[_SECTIONS[folder]].append(entry)
            else:
                api = (i for i, item in enumerate(nav) if isinstance(item, dict) and "API reference" in item)
                at = next(api, len(nav))
                nav.insert(at, entry)
    return config

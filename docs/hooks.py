"""MkDocs hooks: the live ``--help`` of the command-line tools, and a nav that takes new pages.

- A line ``<!-- help: advgym-evaluate -->`` (or ``advgym-replay``) in a page is replaced by that
  tool's ``--help`` text, as the installed advgym prints it, so the options page cannot drift from
  the code.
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


def _help(tool: str) -> str:
    os.environ["COLUMNS"] = "100"  # argparse wraps at the terminal width: fix it for a stable page
    from advgym import cli

    parser = cli.evaluate_parser() if tool == "advgym-evaluate" else cli.replay_parser()
    return parser.format_help()


def on_page_markdown(markdown: str, **_: Any) -> str:
    """Replace each help marker with the tool's help text in a code block."""
    return _MARKER.sub(lambda m: "```text\n" + _help(m.group(1)).rstrip() + "\n```", markdown)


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

"""MkDocs hook: put the live ``--help`` of the command-line tools into the docs.

A line ``<!-- help: advgym-evaluate -->`` (or ``advgym-replay``) in a page is replaced by that
tool's ``--help`` text, as the installed advgym prints it, so the options page cannot drift from
the code.
"""

from __future__ import annotations

import os
import re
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

r"""Text that reaches a terminal or a file people open: control characters escaped, shell words quoted.

A policy path, an env id or a checkpoint name can hold control characters (ESC starts the sequences
that move a terminal's cursor, retitle its window or rewrite what it shows). Printed raw, on stdout or
stderr or in a ``failures.csv`` someone prints with ``cat``, they drive the terminal.
:func:`escape_control` writes each as its Python escape (``\x1b``); :func:`shell_join` quotes a command
so that it is safe to show and still runs.

Example:
    >>> escape_control("run\x1b]0;owned\x07/model.zip")
    'run\\x1b]0;owned\\x07/model.zip'
    >>> shell_join(["advgym-replay", "--policy", "a b/\x1b[2J.zip"])
    "advgym-replay --policy $'a b/\\x1b[2J.zip'"

"""

from __future__ import annotations

import re
import shlex
from collections.abc import Iterable

CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")
"""The C0 and C1 control characters but tab and newline, and DEL: what a terminal may act on."""


def escape_control(text: object) -> str:
    r"""``str(text)`` with each control character (but tab and newline) written as its Python escape, ``\x1b``."""
    return CONTROL.sub(lambda m: repr(m.group(0))[1:-1], str(text))


def _shell_word(word: str) -> str:
    if not CONTROL.search(word) and "\n" not in word and "\t" not in word:
        return shlex.quote(word)
    inner = word.replace("\\", "\\\\").replace("'", "\\'").replace("\n", "\\n").replace("\t", "\\t")
    utf8 = CONTROL.sub(lambda m: "".join(f"\\x{b:02x}" for b in m.group(0).encode()), inner)  # U+009B: \xc2\x9b
    return f"$'{utf8}'"  # ANSI-C quoting (bash, zsh, ksh, POSIX.1-2024 sh): the shell makes the same bytes


def shell_join(words: Iterable[object]) -> str:
    r"""The command ``words`` quoted for a shell, control characters as ``$'\x1b'`` (safe to print, and it runs)."""
    return " ".join(_shell_word(str(w)) for w in words)

"""Paths a data file names, kept inside the directory that holds it, symlinks resolved.

A checkpoint ``index.json`` names the zips beside it, an ``avf.json`` its weights: a name that leaves
the directory (``../x.zip``, an absolute path) or a symlink in the directory whose target lies
outside it would make advgym read, and for a zip unpickle, a file the directory does not hold. Both
are refused. Every symlink is resolved before the check, on the directory as on the file, so a run
directory that is itself a symlink is fine.

Example:
    >>> import tempfile
    >>> root = Path(tempfile.mkdtemp())
    >>> (root / "inside.zip").touch()
    >>> (root / "link.zip").symlink_to("/etc/hostname")
    >>> resolved_inside(root, "inside.zip") == (root / "inside.zip").resolve(), resolved_inside(root, "link.zip")
    (True, None)

"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def resolved_inside(directory: Path, relative: str | Path) -> Path | None:
    """``directory / relative`` with every symlink resolved, if it lies inside ``directory`` (resolved too), else None.

    A symlink loop, or a path the system cannot resolve, is None too.
    """
    try:
        root = Path(directory).resolve()
        target = (Path(directory) / relative).resolve()
    except (OSError, RuntimeError):  # RuntimeError: a symlink loop (Python < 3.13)
        return None
    return target if target.is_relative_to(root) and target != root else None


def file_in_directory(directory: Path, name: Any, *, field: str, place: str, hint: str) -> Path:
    """``directory / name``, where ``name`` (read from a data file) is a file name that stays in ``directory``.

    Args:
        directory: The directory holding the data file.
        name: The value the file gave.
        field: The field's name for the message (``"'path'"``).
        place: The directory as the message names it (``"the index's directory"``).
        hint: What the user should know (``"an index lists only the checkpoints beside it"``).

    Raises:
        ValueError: ``name`` is not a plain file name, or is a symlink whose target lies outside ``directory``.

    """
    if not isinstance(name, str) or name in ("", ".", "..") or Path(name).name != name:
        raise ValueError(f"{field} must be a file name in {place}, got {name!r}; {hint}")
    path = Path(directory) / name
    if resolved_inside(directory, name) is None:
        try:
            target = f"a symlink to {path.resolve()}"
        except (OSError, RuntimeError) as e:
            target = f"a symlink that does not resolve ({e})"
        raise ValueError(f"{field} must be a file name in {place}, got {name!r}, {target}, outside it; {hint}")
    return path

"""The checkpoint index: ``checkpoints/index.json``, which tags each saved policy with its θ.

:class:`~advgym.AVFDataCallback` (``checkpoint_freq=...``) saves ``checkpoints/ckpt-<timesteps>.zip``
and lists each in ``index.json`` beside it, a JSON list of::

    {"path": "ckpt-000020000.zip", "timesteps": 20000, "progress": 0.2, "noise": 0.0}

``path`` is a file name in the index's own directory; ``progress`` and ``noise`` are the
checkpoint's θ (see :mod:`advgym.data.theta`). Every reader and writer of the file goes through
:func:`read_index` and :func:`write_index`.

Example:
    >>> import tempfile
    >>> from advgym.data.checkpoints import CheckpointEntry, read_index, write_index
    >>> directory = tempfile.mkdtemp()
    >>> _ = write_index(directory, [CheckpointEntry("ckpt-000020000.zip", timesteps=20000, progress=0.2)])
    >>> entry = read_index(directory)[0]
    >>> entry.name, entry.theta.tolist()
    ('ckpt-000020000.zip', [0.2, 0.0])

"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from advgym.common.paths import file_in_directory
from advgym.data.dataset import atomic_write_json
from advgym.data.theta import THETA_NAMES, theta_vector

INDEX_NAME = "index.json"
"""The index's file name, in the checkpoint directory."""


@dataclass(frozen=True)
class CheckpointEntry:
    """One checkpoint of the index: its file and the θ of the agent it holds."""

    name: str
    """The policy file's name, in the index's directory (e.g. ``ckpt-000020000.zip``)."""
    timesteps: int
    """``num_timesteps`` when it was saved."""
    progress: float
    """θ progress: ``timesteps / total_timesteps``, in [0, 1]."""
    noise: float = 0.0
    """θ noise: the exploration-noise level of the agent, in [0, 1] (0: the policy as saved)."""
    directory: Path = field(default=Path(), compare=False)
    """The index's directory (set by :func:`read_index`)."""

    def __post_init__(self) -> None:
        file_in_directory(Path(self.directory), self.name, field="'path'", place="the index's directory",
                          hint="an index lists only the checkpoints beside it")  # fmt: skip
        if isinstance(self.timesteps, bool) or not isinstance(self.timesteps, (int, np.integer)) or self.timesteps < 0:
            raise ValueError(f"'timesteps' must be a non-negative integer, got {self.timesteps!r}")
        for key in ("progress", "noise"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not 0.0 <= value <= 1.0:
                raise ValueError(f"{key!r} must be a number in [0, 1], got {value!r}")
        object.__setattr__(self, "timesteps", int(self.timesteps))
        object.__setattr__(self, "progress", float(self.progress))
        object.__setattr__(self, "noise", float(self.noise))
        object.__setattr__(self, "directory", Path(self.directory))

    @property
    def path(self) -> Path:
        """The policy file: ``directory / name``."""
        return self.directory / self.name

    @property
    def theta(self) -> np.ndarray:
        """θ = (progress, noise), its columns in :data:`~advgym.data.theta.THETA_NAMES` order."""
        return theta_vector(self.progress, self.noise, THETA_NAMES)

    def to_json(self) -> dict[str, Any]:
        """The entry as ``index.json`` holds it."""
        return {"path": self.name, "timesteps": self.timesteps, "progress": self.progress, "noise": self.noise}


def index_path(directory: str | os.PathLike[str]) -> Path:
    """``<directory>/index.json``."""
    return Path(directory) / INDEX_NAME


def read_index(directory: str | os.PathLike[str]) -> list[CheckpointEntry]:
    """Read and check ``<directory>/index.json``, in file order.

    Raises:
        FileNotFoundError: there is no index in ``directory``.
        ValueError: the file is not JSON, not a list of entries, or an entry lacks a field, has one
            of the wrong type or range, or names a file outside ``directory`` (e.g. ``../x.zip``).

    """
    directory = Path(directory)
    path = index_path(directory)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found; a checkpoint directory written by AVFDataCallback(checkpoint_freq=...) has one"
        )
    try:
        entries = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not a checkpoint index: not valid JSON ({e})") from e
    if not isinstance(entries, list):
        raise ValueError(f"{path} is not a checkpoint index: expected a list of entries, got {type(entries).__name__}")
    return [_entry(path, number, raw) for number, raw in enumerate(entries)]


def _entry(path: Path, number: int, raw: Any) -> CheckpointEntry:
    where = f"{path} entry {number}"
    if not isinstance(raw, dict):
        raise ValueError(f"{where} is not a checkpoint index entry: expected an object, got {raw!r}")
    missing = [key for key in ("path", "timesteps", "progress") if key not in raw]
    if missing:
        raise ValueError(f"{where} lacks {missing}; an entry is {{path, timesteps, progress, noise}}")
    try:
        return CheckpointEntry(raw["path"], raw["timesteps"], raw["progress"], raw.get("noise", 0.0), path.parent)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from e


def write_index(directory: str | os.PathLike[str], entries: Sequence[CheckpointEntry]) -> Path:
    """Write ``<directory>/index.json`` atomically, listing ``entries`` by file name; returns its path."""
    path = index_path(directory)
    atomic_write_json(path, [entry.to_json() for entry in entries])
    return path

"""SHA-256, the one hash advgym writes: of a file's bytes and of JSON-able settings.

Every digest advgym stores or compares comes from here: the policy file an episode log is keyed
by, the dataset an AVF was fitted on, an AVF's weights and the cache keys built from them.

Example:
    >>> from advgym.common.hashing import json_sha256
    >>> json_sha256({"b": 1, "a": [2.0, "x"]})[:16]
    'c3ea8be4db13eafc'

"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def json_sha256(obj: Any) -> str:
    """Hex SHA-256 of ``obj`` as JSON with sorted keys (values JSON cannot hold are written as ``str``)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def files_sha256(paths: Iterable[str | os.PathLike[str]]) -> str:
    """Hex SHA-256 over files' names and contents, in the order given: of each name, NUL, its file_sha256, NUL."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(Path(path).name.encode() + b"\0" + file_sha256(path).encode() + b"\0")
    return digest.hexdigest()

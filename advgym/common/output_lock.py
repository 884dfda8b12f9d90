"""One evaluation at a time per output directory: a second writer into the same ``--out`` is refused.

Two evaluations into one directory would each run every episode and append it to the same
``episodes.jsonl``: the numbers stay right, but the work doubles silently and the log fills with
duplicates. :func:`output_lock` holds an exclusive ``flock`` on ``<out>/.lock`` while an evaluation
writes there. The file names the holder's process id for the message the second writer gets, and
is removed when the evaluation ends. The kernel drops the lock when its process ends, however it
ends (SIGKILL too), so the file a killed run leaves behind never blocks the next run. Where
``fcntl`` does not exist (Windows) nothing is locked.

Example:
    >>> import tempfile
    >>> from advgym.common.output_lock import output_lock
    >>> out = tempfile.mkdtemp()
    >>> with output_lock(out):
    ...     with output_lock(out):  # the same thread may take it again (advgym-evaluate, then evaluate())
    ...         pass
    >>> import os
    >>> os.listdir(out)  # a finished evaluation leaves no lock file
    []

"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_FILE", "OutputInUseError", "output_lock"]

LOCK_FILE = ".lock"
"""The lock file's name in the output directory."""


class OutputInUseError(OSError):
    """Another process is writing to the output directory."""


_held: dict[tuple[Path, int], int] = {}
"""(directory, thread id) -> how many times this thread holds the directory's lock."""
_held_guard = threading.Lock()


@contextlib.contextmanager
def output_lock(directory: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold ``directory``'s lock (creating the directory) for the ``with`` block.

    If the block fails and left nothing in a directory it created but the lock file, the
    directory is removed again: bad input leaves no empty output directory behind.

    Raises:
        OutputInUseError: another process (or thread) holds the lock; the message names its pid.

    """
    path = Path(directory)
    key = (path.resolve(), threading.get_ident())
    with _held_guard:
        depth = _held.get(key, 0)
        _held[key] = depth + 1
    try:
        if depth > 0 or fcntl is None:
            yield path
            return
        created = not path.exists()
        try:
            path.mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError) as e:  # a file where the directory (or a parent) would go
            blocker = next((q for q in (path, *path.parents) if q.exists() and not q.is_dir()), path)
            raise NotADirectoryError(
                f"cannot make the output directory {path}: {blocker} is a file; choose another output directory"
            ) from e
        fd = _acquire(path)
        try:
            yield path
        except BaseException:
            if created and [p.name for p in path.iterdir()] == [LOCK_FILE]:
                (path / LOCK_FILE).unlink()
                path.rmdir()
            raise
        finally:
            with contextlib.suppress(FileNotFoundError):
                (path / LOCK_FILE).unlink()  # still held: a writer that opened it sees another inode and retries
            os.close(fd)  # releases the lock
    finally:
        with _held_guard:
            _held[key] -= 1
            if not _held[key]:
                del _held[key]


def _acquire(directory: Path) -> int:
    """Open and lock ``directory/.lock``; return its descriptor, with this process's id written in it."""
    assert fcntl is not None
    lock = directory / LOCK_FILE
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip()
            os.close(fd)
            who = f"process {holder}" if holder.isdigit() else "another process"
            raise OutputInUseError(
                f"another evaluation ({who}) is writing to {directory}; wait for it to finish or choose another "
                "output directory (--out)"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:  # the holder we waited on may have removed the file (see output_lock): lock the new one
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd

"""Worker processes that do not outlive the process they work for.

A SIGKILL of ``advgym-evaluate`` (by hand, or the out-of-memory killer) runs no clean-up. Its
rollout workers then waited forever for work, and kept the multiprocessing fork server and
resource tracker alive with them (about 1 GB per killed run). :func:`exit_with_parent`, called in
every worker as it starts, ends the worker as soon as the process that owns the pool is gone:

* on Linux, ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the worker when its parent dies
  (with the forkserver start method that parent is the fork server);
* everywhere, a daemon thread that waits for the owner to exit (``os.pidfd_open`` where the kernel
  has it, else polling twice a second) and then ends the worker.

The fork server and the resource tracker need nothing: they exit by themselves once the owner
and the last worker are gone, as they read end-of-file on pipes only those hold.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import signal
import sys
import threading
import time

__all__ = ["exit_with_parent"]

PR_SET_PDEATHSIG = 1
"""``prctl`` option from ``<linux/prctl.h>``: the signal a process gets when its parent dies."""
POLL_INTERVAL_S = 0.5
"""How often the watch thread checks the owner where there is no ``pidfd_open``."""
EXIT_CODE = 128 + signal.SIGHUP
"""A worker that outlived its owner exits with this code (as if hung up on)."""


def exit_with_parent(owner_pid: int) -> None:
    """Make this process exit as soon as ``owner_pid`` (the process that started it) has exited."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):  # no libc with prctl: the watch thread does it alone
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if not _alive(owner_pid):  # it died before we got here
        os._exit(EXIT_CODE)
    threading.Thread(target=_watch, args=(owner_pid,), name="advgym-parent-watch", daemon=True).start()


def _watch(pid: int) -> None:
    try:
        fd = os.pidfd_open(pid)  # becomes readable when the process exits; no pid reuse race
    except (AttributeError, OSError):
        fd = None
    if fd is not None:
        select.select([fd], [], [])
    else:
        while _alive(pid):
            time.sleep(POLL_INTERVAL_S)
    os._exit(EXIT_CODE)


def _alive(pid: int) -> bool:
    """Whether process ``pid`` is running (an exited one its parent has not reaped yet counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, as another user's process
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return True

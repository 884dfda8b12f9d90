"""MuJoCo's off-screen renderer, checked before it is used: one clear error instead of MuJoCo's tracebacks.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when it is first imported and raises a bare
``RuntimeError`` for a value it does not know; a backend whose library is missing (``osmesa``
without libOSMesa) fails on the first frame and then prints two "Exception ignored in ``__del__``"
tracebacks from the half-built contexts. :func:`check_mujoco_gl` checks the value before anything
imports MuJoCo, :func:`check_mujoco_rendering` starts one context before an env renders.

Example:
    >>> import os
    >>> os.environ.get("MUJOCO_GL") in (None, "egl") and check_mujoco_gl() is None
    True

"""

from __future__ import annotations

import gc
import os
import platform
import sys

_VALID = {"", "enable", "enabled", "on", "true", "1", "glfw", "disable", "disabled", "off", "false", "0"}
_BY_SYSTEM = {"Linux": {"glx", "egl", "osmesa"}, "Windows": {"wgl"}, "Darwin": {"cgl"}}


def check_mujoco_gl() -> None:
    """Raise a ``ValueError`` naming ``MUJOCO_GL`` if MuJoCo would refuse its value (as its import does).

    Raises:
        ValueError: ``MUJOCO_GL`` is set to a value that is not a backend of MuJoCo on this system.

    """
    value = os.environ.get("MUJOCO_GL")
    if value is None:
        return
    backends = _BY_SYSTEM.get(platform.system(), set())
    if value.lower().strip() not in _VALID | backends:
        raise ValueError(
            f"MUJOCO_GL={value!r} is not one of MuJoCo's renderers ({', '.join(sorted(backends | {'glfw'}))}): "
            "unset it, or set MUJOCO_GL=egl for off-screen rendering"
        )


def check_mujoco_rendering() -> None:
    """Start (and free) one off-screen MuJoCo OpenGL context; a ``ValueError`` naming ``MUJOCO_GL`` if it cannot.

    Raises:
        ValueError: ``MUJOCO_GL`` is invalid, or its backend cannot start (its library is missing).

    """
    check_mujoco_gl()
    import mujoco

    problem = None
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _: None  # the half-built context's __del__ fails too: that is not news
    try:
        try:
            context = mujoco.GLContext(8, 8)
            context.make_current()
            context.free()
        except Exception as e:  # any failure of the GL library is the same one-line error
            problem = " ".join(f"{type(e).__name__}: {e}".split())
        gc.collect()  # run the half-built context's __del__ now, while it is silenced
    finally:
        sys.unraisablehook = hook
    if problem is not None:
        backend = os.environ.get("MUJOCO_GL", "(unset)")
        raise ValueError(
            f"MuJoCo cannot render off-screen with MUJOCO_GL={backend} ({problem}); install that backend's "
            "library, or set MUJOCO_GL=egl (--no-video renders nothing)"
        )

"""An OpenGL backend for MuJoCo's offscreen renderer on a machine without a display.

MuJoCo picks its OpenGL platform from MUJOCO_GL when its renderer module loads, and defaults
to GLFW, which needs a display. So that `gym.make(..., render_mode="rgb_array")` renders on a
headless machine with no environment variables set, `offscreen_context()` runs where an env makes
its first renderer: if MuJoCo settled on GLFW in a process without a display, it hands the
renderer an EGL or OSMesa context class instead (EGL if its library is installed, else OSMesa).
It must run before anything tries GLFW: after a failed GLFW start, MuJoCo cannot switch
platforms within the process. Importing coaegis sets no environment variable; only making a
renderer this way sets PyOpenGL's platform, which the EGL and OSMesa contexts need.

A user's own MUJOCO_GL is never overridden; with neither library installed, nothing changes and
the env's renderer raises its error saying what to install.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

_LIBRARIES = (("egl", "EGL"), ("osmesa", "OSMesa"))


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _available() -> str | None:
    """The first of EGL, OSMesa whose library the loader finds, or None."""
    for backend, library in _LIBRARIES:
        if ctypes.util.find_library(library):
            return backend
    return None


def offscreen_context() -> str | None:
    """Give MuJoCo's renderer an EGL or OSMesa context class when it settled on GLFW in a process
    without a display (MUJOCO_GL unset); returns the backend chosen, or None when nothing needed
    or could be done."""
    if "MUJOCO_GL" in os.environ or _has_display() or "OpenGL" in sys.modules:
        return None  # the user's choice, a display, or a PyOpenGL platform already fixed
    from mujoco.rendering.classic import gl_context

    if getattr(gl_context.GLContext, "__module__", "") != "mujoco.glfw":
        return None
    backend = _available()
    if backend is None:
        return None
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    if backend == "egl":
        from mujoco.egl import GLContext
    else:
        from mujoco.osmesa import GLContext
    gl_context.GLContext = GLContext
    return backend

"""One headless OpenGL context per process.

PyOpenGL picks its platform (EGL, OSMesa, GLX) once, when ``OpenGL`` is first
imported, from ``PYOPENGL_PLATFORM``. We choose EGL by default (Mesa on CPU
machines, the NVIDIA driver on GPU machines) and OSMesa when no EGL library is
installed, unless the user already chose. The context is created lazily and
keyed by process id, so a renderer built in a parent process and used inside a
forked ``DataLoader`` worker gets a fresh context of its own there.

Mesa's software rasteriser (llvmpipe) runs helper threads that do not survive
``fork()``: a child process that renders after its parent did would hang. We
therefore default ``LP_NUM_THREADS=0`` (rasterise in the calling thread),
which is no slower for the small images the refiner renders; other drivers
ignore the variable.
"""
from __future__ import annotations

import ctypes.util
import os
import sys
import threading
from contextlib import contextmanager
from typing import Any, Iterator

PLATFORM_HELP = (
    "cir renders headlessly with pyrender and needs either EGL (libEGL, e.g. Mesa's "
    "libegl1 or the NVIDIA driver; PYOPENGL_PLATFORM=egl) or OSMesa (libOSMesa; "
    "PYOPENGL_PLATFORM=osmesa)."
)

_context: Any = None  # the pyrender platform object of this process
_context_pid: int | None = None
_lock = threading.RLock()  # one thread renders at a time: the context and the scenes are shared


def select_platform() -> str:
    """Set ``PYOPENGL_PLATFORM`` (if unset) to ``egl`` or ``osmesa`` and return it.

    Must run before ``OpenGL`` is imported; :mod:`cir.render` calls it on import.
    """
    os.environ.setdefault("LP_NUM_THREADS", "0")  # fork-safe llvmpipe (see module docstring)
    chosen = os.environ.get("PYOPENGL_PLATFORM")
    if chosen:
        return chosen
    if "OpenGL" in sys.modules:
        # Too late to choose: PyOpenGL already picked its platform.
        return ""
    if ctypes.util.find_library("EGL"):
        os.environ["PYOPENGL_PLATFORM"] = "egl"
    elif ctypes.util.find_library("OSMesa"):
        os.environ["PYOPENGL_PLATFORM"] = "osmesa"
    else:
        raise RuntimeError(f"no headless OpenGL library found. {PLATFORM_HELP}")
    return os.environ["PYOPENGL_PLATFORM"]


def _create_platform(width: int, height: int) -> Any:
    platform = os.environ.get("PYOPENGL_PLATFORM", "")
    try:
        if platform == "egl":
            from pyrender.platforms.egl import EGLPlatform

            ctx = EGLPlatform(width, height)
        elif platform == "osmesa":
            from pyrender.platforms.osmesa import OSMesaPlatform

            ctx = OSMesaPlatform(width, height)
        else:
            raise RuntimeError(f"PYOPENGL_PLATFORM={platform!r} is not a headless platform")
        ctx.init_context()
        ctx.make_current()
    except Exception as err:  # any GL/EGL failure: say what to install or set
        raise RuntimeError(f"could not create a headless OpenGL context with PYOPENGL_PLATFORM={platform!r}: {err}. {PLATFORM_HELP}") from err
    return ctx


def gl_context() -> Any:
    """The current process's OpenGL context (created on first use), made current."""
    global _context, _context_pid
    pid = os.getpid()
    if _context is None or _context_pid != pid:
        # After a fork the parent's context is unusable here; never touch it, just replace it.
        _context = _create_platform(64, 64)
        _context_pid = pid
    else:
        _context.make_current()
    return _context


def context_pid() -> int | None:
    """Process id that owns the current context (None before the first render)."""
    return _context_pid


@contextmanager
def rendering(current: bool = True) -> Iterator[Any]:
    """The process's context, current in the calling thread for the block, one thread at a time
    (``current=False``: only the one-at-a-time, for changes to a scene; yields None).

    An EGL context may be current in one thread only, so it is released on the way out: the
    refiner renders from several threads when it refines objects side by side.
    """
    with _lock:
        if not current:
            yield None
            return
        ctx = gl_context()
        try:
            yield ctx
        finally:
            if threading.current_thread() is not threading.main_thread():
                release_context()


@contextmanager
def lent_context() -> Iterator[None]:
    """For the block, this thread (the main one) leaves the context to other threads that render
    (EGL lets a context be current in one thread only), and takes it back after: a main thread
    left without it hangs the EGL of a child forked later (a DataLoader worker)."""
    release_context()
    try:
        yield
    finally:
        with _lock:
            if _context is not None and _context_pid == os.getpid():
                _context.make_current()


def release_context() -> None:
    """Leave this thread without a current context, so that another thread may render. The main
    thread keeps its context current between renders (see :func:`lent_context`)."""
    with _lock:
        if _context is None or _context_pid != os.getpid() or os.environ.get("PYOPENGL_PLATFORM") != "egl":
            return  # OSMesa binds per call; pyrender's make_uncurrent does nothing
        from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

        eglMakeCurrent(_context._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)

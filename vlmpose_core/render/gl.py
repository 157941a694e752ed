"""The process-wide headless OpenGL context (moderngl on EGL, Mesa llvmpipe) and GL conventions.

One context serves every :class:`~vlmpose_core.render.renderer.Renderer` in the process;
it is guarded by a re-entrant lock, so renderers may be built and used from any thread,
several at once: wrap every GL call in ``with gl_current(ctx):``.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import TYPE_CHECKING

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.camera import Camera

if TYPE_CHECKING:  # only for the annotations: moderngl is imported when the context is made
    import moderngl

_EGL_HELP = (
    "no headless OpenGL (EGL) context could be created ({why}); install Mesa's EGL, e.g. "
    "'apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri', then retry"
)

_GL_LOCK = threading.RLock()
_GL_CTX = None


def gl_context():
    """The process-wide moderngl EGL context (created on first use). Use it through :func:`gl_current`."""
    global _GL_CTX
    with _GL_LOCK:
        if _GL_CTX is None:
            try:
                import moderngl
            except ImportError as exc:  # pragma: no cover - dependency of the package
                raise VlmposeError(f"the renderer needs moderngl ({exc}); run 'pip install moderngl'") from None
            try:
                # moderngl's stub types each **settings value as a dict; the backend is a string
                ctx = moderngl.create_standalone_context(backend="egl", require=330)  # type: ignore[arg-type]
            except Exception as exc:  # noqa: BLE001 - any failure here means no EGL
                raise VlmposeError(
                    _EGL_HELP.format(why=str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
                ) from None
            ctx.__exit__(None, None, None)  # not current on the creating thread; every user enters it
            _GL_CTX = ctx
        return _GL_CTX


_GL_DEPTH = threading.local()

_UNOWNED: list = []
"""GL objects whose owner was collected without being closed, released by the next :func:`gl_current`."""


def release_later(objects) -> None:
    """Have ``objects`` (moderngl objects) released the next time a thread makes the context current.

    For finalizers: the garbage collector runs them on whichever thread allocates, at any point of
    its code (inside a GL call, or holding locks the GL lock's holder waits on), so they must neither
    call GL nor wait for the lock. ``list.extend`` takes neither.
    """
    _UNOWNED.extend(objects)


@contextmanager
def gl_current(ctx):
    """Hold the GL lock with ``ctx`` current on this thread; re-entrant per thread."""
    with _GL_LOCK:
        depth = getattr(_GL_DEPTH, "n", 0)
        if depth == 0:
            ctx.__enter__()
            while _UNOWNED:
                _UNOWNED.pop().release()
        _GL_DEPTH.n = depth + 1
        try:
            yield ctx
        finally:
            _GL_DEPTH.n = depth
            if depth == 0:
                ctx.__exit__(None, None, None)


def set_uniform(prog, name: str, value) -> None:
    """Set a uniform if the program uses it (GLSL compilers drop unused ones)."""
    if name in prog:
        if isinstance(value, bytes):
            prog[name].write(value)
        else:
            prog[name].value = value


def uniform(prog: moderngl.Program, name: str) -> moderngl.Uniform:
    """The uniform ``name`` of ``prog``, one its shaders use (a KeyError when they do not)."""
    import moderngl

    member = prog[name]
    assert isinstance(member, moderngl.Uniform), f"'{name}' of the program is not a uniform"
    return member


def gl_projection(cam: Camera, near: float, far: float) -> np.ndarray:
    """(4, 4) OpenCV camera coordinates -> GL clip space, matching :meth:`Camera.project` pixel centres."""
    W, H = cam.width, cam.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * cam.fx / W
    P[0, 2] = 2.0 * (cam.cx + 0.5) / W - 1.0
    P[1, 1] = 2.0 * cam.fy / H  # image row 0 at GL's bottom row: read-back needs no flip
    P[1, 2] = 2.0 * (cam.cy + 0.5) / H - 1.0
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P

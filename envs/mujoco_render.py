"""MuJoCo import and offscreen renderers shared by the MuJoCo envs (``pusher_walls``, ``kitchen``).

``mujoco`` here is the module imported with a working offscreen GL backend: ``MUJOCO_GL`` is read
by mujoco at import, so it is chosen first: the user's value if set, else ``egl`` where libEGL
exists, else ``osmesa`` where libOSMesa exists, else ``disable`` (then the envs draw their
pictures with OpenCV). If the chosen backend's library does not load, mujoco is imported again
with GL disabled, with one warning.

``RendererCache`` keeps one ``mujoco.Renderer`` per (thread, image size), made on first use and
reused: a GL context belongs to the thread that made it, and the label gateway renders from
request threads.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
import threading
import warnings

#: why MuJoCo cannot render in this process (None: it can, as far as we know). Set once a renderer
#: failed to be made: trying again after such a failure can abort the interpreter (a C++ static
#: initialisation left half done), so every later attempt, by any env, raises this at once.
GL_UNAVAILABLE: str | None = None


def import_mujoco():
    """Import mujoco with a working offscreen GL backend, or with GL disabled (see the module doc)."""
    global GL_UNAVAILABLE
    if "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        # imported before us (plain `import mujoco`, gymnasium_robotics) with its default, windowed GL
        # backend, on a machine without a display: no renderer can be made, and trying may abort
        GL_UNAVAILABLE = ("mujoco was imported before fewhug.envs with MUJOCO_GL unset and no display; "
                          "set MUJOCO_GL=egl (or osmesa) before importing it to render with MuJoCo")
        return sys.modules["mujoco"]
    if "MUJOCO_GL" not in os.environ:
        if ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa") is not None:
            os.environ["MUJOCO_GL"] = "osmesa"
        elif ctypes.util.find_library("EGL") is None:
            os.environ["MUJOCO_GL"] = "disable"
        os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco
    except (AttributeError, ImportError, OSError) as e:  # the backend's library would not load
        if os.environ.get("MUJOCO_GL") == "disable":
            raise
        warnings.warn(f"envs: MUJOCO_GL={os.environ['MUJOCO_GL']} failed to load ({e}); "
                      "rendering falls back to OpenCV", RuntimeWarning, stacklevel=2)
        for name in [m for m in sys.modules if m == "mujoco" or m.startswith(("mujoco.", "OpenGL"))]:
            del sys.modules[name]
        os.environ["MUJOCO_GL"] = "disable"
        import mujoco
    return mujoco


mujoco = import_mujoco()

#: renderers made by threads other than the one that closed their env: a GL context can only be
#: freed by the thread it is current in, so they are parked here until the process exits
_OTHER_THREADS_RENDERERS: list = []


class RendererCache:
    """One ``mujoco.Renderer`` of ``model`` per (thread, size); hold ``lock`` while using one."""

    def __init__(self, model, max_geom: int = 64):
        self.model = model
        self.max_geom = int(max_geom)
        self.lock = threading.Lock()
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    def get(self, size: int):
        """This thread's renderer of ``size`` x ``size`` pixels (call with ``lock`` held)."""
        global GL_UNAVAILABLE
        key = (threading.get_ident(), int(size))
        renderer = self._renderers.get(key)
        if renderer is None:
            if GL_UNAVAILABLE is not None:
                raise RuntimeError(GL_UNAVAILABLE)
            vis = self.model.vis.global_
            if size > vis.offwidth or size > vis.offheight:
                vis.offwidth = vis.offheight = max(int(size), vis.offwidth, vis.offheight)
            try:
                renderer = mujoco.Renderer(self.model, int(size), int(size), max_geom=self.max_geom)
            except Exception as e:
                GL_UNAVAILABLE = f"{type(e).__name__}: {e}"
                raise
            self._renderers[key] = renderer
        return renderer

    # A copy (pickle, deepcopy: vector envs, checkpoints) gets the model and makes its own renderers:
    # GL contexts and locks belong to this process and thread.
    def __getstate__(self) -> dict:
        return {"model": self.model, "max_geom": self.max_geom}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["model"], state["max_geom"])

    def close(self) -> None:
        """Free this thread's renderers; park the other threads' (see ``_OTHER_THREADS_RENDERERS``)."""
        with self.lock:
            me = threading.get_ident()
            for (tid, _), r in self._renderers.items():
                if tid == me:
                    r.close()
                else:
                    _OTHER_THREADS_RENDERERS.append(r)
            self._renderers.clear()

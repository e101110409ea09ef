"""Choose MuJoCo's offscreen OpenGL backend before mujoco is imported.

MuJoCo reads MUJOCO_GL once, at import. An explicit setting is always respected. Otherwise EGL is used when
libEGL can open a display (headless GPU or Mesa), else OSMesa (pure software). `cover.sim` imports this
module first, so `import cover.sim` leaves a working choice in place for every later mujoco import.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

log = logging.getLogger(__name__)


def _egl_usable() -> bool:
    """True when libEGL loads and initialises a device display, as mujoco.egl does (no context is made)."""
    path = ctypes.util.find_library("EGL")
    if path is None:
        return False
    try:
        egl = ctypes.CDLL(path)
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        query_addr = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
        display_addr = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
        if not query_addr or not display_addr:
            return False
        query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int))(
            query_addr
        )
        get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p)(display_addr)
        devices = (ctypes.c_void_p * 8)()
        count = ctypes.c_int(0)
        if not query(8, devices, ctypes.byref(count)) or count.value < 1:
            return False
        egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        platform_device = 0x313F  # EGL_PLATFORM_DEVICE_EXT
        for i in range(count.value):
            display = get_display(platform_device, devices[i], None)
            # no eglTerminate: the display is shared per device, terminating it would kill live contexts
            if display and egl.eglInitialize(display, None, None):
                return True
        return False
    except (OSError, AttributeError):
        return False


def configure() -> str:
    """Set MUJOCO_GL (and PYOPENGL_PLATFORM) if unset; return the backend in effect."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        log.warning("mujoco was imported before cover.sim; its OpenGL backend can no longer be chosen")
        return ""
    backend = "egl" if _egl_usable() else "osmesa"
    if backend == "osmesa":
        log.info("EGL is not usable here; rendering with OSMesa (software)")
    os.environ["MUJOCO_GL"] = backend
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


BACKEND = configure()

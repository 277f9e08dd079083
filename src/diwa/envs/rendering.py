"""Headless rendering backend selection for MuJoCo (OSMesa, EGL or GLFW).

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported, so the
choice must be made before that import; ``select_backend`` does it and is idempotent.
"""
from __future__ import annotations

import ctypes.util
import os
import sys

from diwa.errors import ConfigError

BACKENDS = ("osmesa", "egl", "glfw")


def _available(backend: str) -> bool:
    lib = {"osmesa": "OSMesa", "egl": "EGL", "glfw": "glfw"}[backend]
    return ctypes.util.find_library(lib) is not None or backend == "glfw"


def select_backend(preference: str = "auto") -> str:
    """Set MUJOCO_GL (and PyOpenGL's platform) for `preference`; returns the backend in force."""
    current = os.environ.get("MUJOCO_GL", "").lower()
    if "mujoco" in sys.modules or current:
        # Too late to change (mujoco imported) or the user chose: respect it.
        chosen = current or "glfw"
        if preference not in ("auto", chosen):
            raise ConfigError(
                f"env.render_backend: asked for {preference!r} but MuJoCo already uses {chosen!r}; "
                f"set MUJOCO_GL={preference} before starting the process"
            )
        return chosen
    if preference == "auto":
        # OSMesa first: on CPU-only machines EGL is often present but cannot make a context.
        chosen = next((b for b in BACKENDS if _available(b)), "osmesa")
    elif preference in BACKENDS:
        chosen = preference
    else:
        raise ConfigError(f"env.render_backend: must be one of auto, {', '.join(BACKENDS)}; got {preference!r}")
    os.environ["MUJOCO_GL"] = chosen
    if chosen in ("osmesa", "egl"):
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return chosen

"""Choose the offscreen OpenGL backend and import robosuite quietly.

MuJoCo and PyOpenGL read ``MUJOCO_GL`` / ``PYOPENGL_PLATFORM`` once, at import, so the choice has to be
made before the first ``import mujoco``. We default to EGL (works on a CPU with Mesa's llvmpipe) and fall
back to nothing silently: a failing backend raises :class:`RenderingUnavailableError` naming the apt
packages and the variable to set, instead of the opaque PyOpenGL traceback.
"""

from __future__ import annotations

import logging
import os
from types import ModuleType

from afp.errors import UserError
from afp.extras import MissingExtraError, require_package

SUPPORTED_BACKENDS = ("egl", "osmesa", "glfw")

HOW_TO_FIX = (
    "Offscreen rendering needs EGL or OSMesa. On Debian/Ubuntu either\n"
    "  apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri   (then MUJOCO_GL=egl, the default), or\n"
    "  apt-get install -y libosmesa6                             (then export MUJOCO_GL=osmesa)."
)


class RenderingUnavailableError(UserError, RuntimeError):
    """No offscreen OpenGL context could be made; the message says how to fix it."""


def select_gl_backend() -> str:
    """Set ``MUJOCO_GL`` (and the matching ``PYOPENGL_PLATFORM``) if unset; return the backend in use."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower() or "egl"
    if backend not in SUPPORTED_BACKENDS:
        raise RenderingUnavailableError(f"MUJOCO_GL={backend!r} is not one of {SUPPORTED_BACKENDS}.\n{HOW_TO_FIX}")
    os.environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def import_mujoco() -> ModuleType:
    """Import MuJoCo after choosing the GL backend (or raise the ``afp[sim]`` install hint)."""
    backend = select_gl_backend()
    try:
        return require_package("mujoco", "sim")
    except MissingExtraError:
        raise
    except Exception as e:  # noqa: BLE001 - mujoco loads the MUJOCO_GL backend's libraries at import
        if _is_gl_failure(e):
            raise RenderingUnavailableError(f"MuJoCo could not load OpenGL for MUJOCO_GL={backend} ({type(e).__name__}: {e}).\n{HOW_TO_FIX}") from e
        raise


_ROBOSUITE: ModuleType | None = None


def import_robosuite() -> ModuleType:
    """Import robosuite with its import-time chatter (macro file, mink IK, robosuite_models) hidden.

    robosuite 1.5.2 warns that its optional mink-based whole-body IK is missing; afp installs robosuite
    without mink on purpose (mink pins numpy<2, lerobot needs numpy 2), and nothing here uses that IK.
    """
    global _ROBOSUITE
    if _ROBOSUITE is not None:
        return _ROBOSUITE
    import_mujoco()
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        suite = require_package("robosuite", "sim")
    except MissingExtraError:
        raise
    except Exception as e:  # noqa: BLE001 - robosuite builds its GL context class at import time
        if _is_gl_failure(e):
            raise RenderingUnavailableError(
                f"robosuite could not load OpenGL for MUJOCO_GL={os.environ.get('MUJOCO_GL')} ({type(e).__name__}: {e}).\n{HOW_TO_FIX}"
            ) from e
        raise
    finally:
        logging.disable(previous)
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    _ROBOSUITE = suite
    return suite


def _is_gl_failure(e: BaseException) -> bool:
    """True when an exception was raised inside PyOpenGL or MuJoCo's GL backends (a missing driver)."""
    tb = e.__traceback__
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename.replace("\\", "/")
        if "/OpenGL/" in name or "/mujoco/egl/" in name or "/mujoco/osmesa/" in name or "renderers/context" in name:
            return True
        tb = tb.tb_next
    return False


def make_gl_context(width: int, height: int):
    """A current offscreen GL context of the selected backend, or a clear error on failure."""
    backend = select_gl_backend()
    mujoco = import_mujoco()
    try:
        from mujoco import gl_context

        ctx = gl_context.GLContext(width, height)
        ctx.make_current()
    except Exception as e:  # noqa: BLE001 - PyOpenGL raises many unrelated types for a missing driver
        raise RenderingUnavailableError(
            f"could not create an offscreen OpenGL context with MUJOCO_GL={backend} ({type(e).__name__}: {e}).\n{HOW_TO_FIX}"
        ) from e
    del mujoco
    return ctx

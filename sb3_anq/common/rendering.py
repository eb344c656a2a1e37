"""
Offscreen MuJoCo rendering without a display or a GPU, in one place for the zoo's
``FastOffscreenRendering`` wrapper, the explanation report and its benchmark.

- :func:`use_offscreen_gl`: ``MUJOCO_GL=egl`` where it is unset on Linux without a display
  (gymnasium would try GLFW there, which cannot work); Mesa's software EGL needs no GPU (Debian:
  ``libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0``). Set ``MUJOCO_GL`` yourself to choose another.
- :func:`lower_offscreen_quality`: MuJoCo's default offscreen quality, a 4096-pixel shadow map and 4x
  multisampling, costs several times the time of a 1024-pixel map without multisampling on a
  software renderer, for no visible gain at report or video sizes.
"""

from __future__ import annotations

import os
import sys
from typing import Any

#: The offscreen quality :func:`lower_offscreen_quality` sets (MuJoCo ``visual/quality``).
SHADOW_SIZE = 1024
OFFSCREEN_SAMPLES = 0


def use_offscreen_gl() -> None:
    """Choose EGL for MuJoCo on Linux without a display, unless ``MUJOCO_GL`` is set; before the first renderer."""
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if sys.platform.startswith("linux") and headless:
        os.environ.setdefault("MUJOCO_GL", "egl")


def lower_offscreen_quality(env: Any, shadow_size: int = SHADOW_SIZE, offscreen_samples: int = OFFSCREEN_SAMPLES) -> bool:
    """
    Lower the offscreen render quality of a MuJoCo env (``env.unwrapped.model.vis.quality``, read when
    its renderer is made, at the first ``render()``); False, and nothing changed, for any other env.
    """
    quality = getattr(getattr(getattr(env.unwrapped, "model", None), "vis", None), "quality", None)
    if quality is None:
        return False
    quality.shadowsize = int(shadow_size)
    quality.offsamples = int(offscreen_samples)
    return True

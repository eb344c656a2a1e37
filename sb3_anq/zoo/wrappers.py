"""Environment wrappers used by ``hyperparams/anq.yml``."""

from __future__ import annotations

import os
import sys
from typing import Any

import gymnasium as gym

OFFSCREEN_RENDER_MODES = ("rgb_array", "depth_array", "rgbd_tuple")


class FastOffscreenRendering(gym.Wrapper):
    """
    Cheaper offscreen MuJoCo rendering, for ``rl_zoo3.record_video``; does nothing to training.

    With a software OpenGL (Mesa llvmpipe through EGL, the case on a machine without a GPU or a
    display) the default quality of the MuJoCo tasks, a 4096-pixel shadow map and 4x multisampling,
    costs about 200 ms a frame; a 1024-pixel shadow map without multisampling about 40-60 ms. These
    are read when the renderer is created, at the first ``render()``. Only an env made with an
    offscreen ``render_mode`` is changed: training (no render mode) and the ``human`` viewer are not.

    On Linux without a display and with ``MUJOCO_GL`` unset, it also sets ``MUJOCO_GL=egl`` for such
    an env: gymnasium's own choice would try GLFW, which cannot work there.

    :param env: the environment (a MuJoCo env; any other env is passed through unchanged)
    :param shadow_size: shadow map size in pixels (MuJoCo ``visual/quality/shadowsize``)
    :param offscreen_samples: multisamples of the offscreen buffer (``visual/quality/offsamples``)
    """

    def __init__(self, env: gym.Env, shadow_size: int = 1024, offscreen_samples: int = 0):
        super().__init__(env)
        if env.render_mode not in OFFSCREEN_RENDER_MODES:
            return
        quality = _mujoco_quality(env.unwrapped)
        if quality is None:
            return
        quality.shadowsize = int(shadow_size)
        quality.offsamples = int(offscreen_samples)
        headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        if sys.platform.startswith("linux") and headless and "MUJOCO_GL" not in os.environ:
            os.environ["MUJOCO_GL"] = "egl"


def _mujoco_quality(env: gym.Env) -> Any:
    model = getattr(env, "model", None)
    return getattr(getattr(model, "vis", None), "quality", None)

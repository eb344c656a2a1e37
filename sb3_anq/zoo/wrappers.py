"""Environment wrappers used by ``hyperparams/anq.yml``."""

from __future__ import annotations

import gymnasium as gym

from sb3_anq.common.rendering import OFFSCREEN_SAMPLES, SHADOW_SIZE, lower_offscreen_quality, use_offscreen_gl

OFFSCREEN_RENDER_MODES = ("rgb_array", "depth_array", "rgbd_tuple")


class FastOffscreenRendering(gym.Wrapper):
    """
    Cheaper offscreen MuJoCo rendering, for ``rl_zoo3.record_video``; does nothing to training.

    Only an env made with an offscreen ``render_mode`` is changed (training has no render mode, and
    the ``human`` viewer is left alone): its shadow map and multisampling are lowered, and on Linux
    without a display ``MUJOCO_GL`` is set to ``egl`` where it is unset (``sb3_anq.common.rendering``
    says why; docs/zoo.md, "Videos without a display", the measured gain).

    :param env: the environment (a MuJoCo env; any other env is passed through unchanged)
    :param shadow_size: shadow map size in pixels (MuJoCo ``visual/quality/shadowsize``)
    :param offscreen_samples: multisamples of the offscreen buffer (``visual/quality/offsamples``)
    """

    def __init__(self, env: gym.Env, shadow_size: int = SHADOW_SIZE, offscreen_samples: int = OFFSCREEN_SAMPLES):
        super().__init__(env)
        if env.render_mode in OFFSCREEN_RENDER_MODES and lower_offscreen_quality(env, shadow_size, offscreen_samples):
            use_offscreen_gl()

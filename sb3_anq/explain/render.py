"""
Frames of stored MuJoCo states, for the report and the viewer: an offscreen ``rgb_array`` env of
its own, into which a stored ``concat(qpos, qvel)`` is set and rendered, and frames as ``data:`` URIs.

Rendering is offscreen (``MUJOCO_GL=egl`` unless set: Mesa's software EGL works with no display and
no GPU); gymnasium reads the variable when its first renderer is made, hence the call at import.
"""

from __future__ import annotations

from sb3_anq.common.rendering import lower_offscreen_quality, use_offscreen_gl

use_offscreen_gl()

import base64  # noqa: E402
import io  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from sb3_anq.common.sim_state import is_mujoco  # noqa: E402


def make_render_env(env_id: str, width: int = 240, height: int = 240, fast: bool = True, **env_kwargs: Any) -> gym.Env:
    """An ``rgb_array`` env for offscreen frames; ``fast`` lowers MuJoCo's shadow and multisample quality."""
    try:
        env = gym.make(env_id, render_mode="rgb_array", width=width, height=height, **env_kwargs)
    except TypeError:  # not a MuJoCo env: no width/height arguments
        env = gym.make(env_id, render_mode="rgb_array", **env_kwargs)
    if fast and is_mujoco(env.unwrapped):
        lower_offscreen_quality(env)
    return env


def _viewers_of(env: gym.Env) -> list[Any]:
    """The offscreen viewers gymnasium's MuJoCo renderer made for ``env`` (none before the first render)."""
    return list((getattr(getattr(env.unwrapped, "mujoco_renderer", None), "_viewers", None) or {}).values())


def close_render_env(env: gym.Env) -> None:
    """
    Close an env made by :func:`make_render_env`, freeing MuJoCo's GL objects in their own context
    first: left to the garbage collector they are freed in whatever context is current then, which
    deletes the framebuffer of the next renderer made in the process (its frames come out black).
    """
    for viewer in _viewers_of(env):
        if hasattr(viewer, "con") and hasattr(viewer, "make_context_current"):
            viewer.make_context_current()
            viewer.con.free()
    env.close()


class StateRenderer:
    """
    Renders MuJoCo simulator states ``concat(qpos, qvel)`` into frames, in an env of its own.

    ``shadows=False`` also drops reflections: about 4x faster on a software renderer (15 against
    58 ms a 128 px Hopper frame), the viewer's setting, where every step of an episode is rendered.
    """

    def __init__(self, env_id: str, width: int, height: int, shadows: bool = True, **env_kwargs: Any):
        self.env = make_render_env(env_id, width, height, **env_kwargs)
        self.unwrapped = self.env.unwrapped
        if not is_mujoco(self.unwrapped):
            self.env.close()
            raise ValueError(f"{env_id} is not a MuJoCo env: its states cannot be rendered.")
        self.env.reset(seed=0)
        self.env.render()  # creates the GL context: not counted in the per-frame time
        if not shadows:
            import mujoco

            for viewer in _viewers_of(self.env):
                viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.nq, self.nv = int(self.unwrapped.model.nq), int(self.unwrapped.model.nv)
        self.seconds = 0.0
        self.n_frames = 0

    def render(self, sim_state: np.ndarray) -> np.ndarray:
        state = np.asarray(sim_state, dtype=np.float64).reshape(-1)
        if state.size != self.nq + self.nv:
            raise ValueError(f"a simulator state of {state.size} floats does not fit this env (qpos {self.nq} + qvel {self.nv}).")
        tic = time.perf_counter()
        self.unwrapped.set_state(state[: self.nq], state[self.nq :])
        frame = np.asarray(self.env.render())
        self.seconds += time.perf_counter() - tic
        self.n_frames += 1
        return frame

    def close(self) -> None:
        close_render_env(self.env)



def image_data_uri(image: np.ndarray, image_format: str = "png", quality: int = 80) -> str:
    """An RGB frame as a ``data:`` URI (``png``, or ``jpeg`` at ``quality``: a third of the bytes for frames)."""
    buffer = io.BytesIO()
    options = {"quality": quality} if image_format == "jpeg" else {}
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buffer, format=image_format, **options)
    return f"data:image/{image_format};base64," + base64.b64encode(buffer.getvalue()).decode()


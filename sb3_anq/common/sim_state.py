"""Reading the MuJoCo simulator state (qpos, qvel) of the envs behind a VecEnv, so that a memory row
can be rendered later (paper Figure 5).

Kept free of torch and matplotlib: the algorithm imports it on its collection path; the
explanation report reads the rows it filled.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper


def base_vec_env(env: VecEnv) -> VecEnv:
    """The innermost VecEnv under any VecEnvWrappers (VecNormalize, VecMonitor, ...)."""
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return env


def is_mujoco(unwrapped: Any) -> bool:
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except ImportError:  # gymnasium without the mujoco extra
        return False
    return isinstance(unwrapped, MujocoEnv)


class SimStateReader:
    """
    Reads ``concat(qpos, qvel)`` of every env of a VecEnv, one row per env, before a step.

    - ``DummyVecEnv`` of MuJoCo envs: read directly from each env's ``data`` (a few microseconds).
    - Other VecEnvs (``SubprocVecEnv``) whose envs have ``state_vector``, only if
      ``allow_round_trip``: one ``env_method`` round trip per step to the workers (about +10% per
      collection step measured, docs/explanations.md), so ANQ does it only when asked explicitly.
    - Anything else: ``dim == 0``, nothing is read.

    :param env: the VecEnv the algorithm collects from (wrappers allowed)
    :param allow_round_trip: whether to read through ``env_method`` from envs in other processes
    """

    def __init__(self, env: VecEnv | None, allow_round_trip: bool = False):
        self.env = env
        self.mode = "none"
        self.dim = 0
        if env is None:
            return
        base = base_vec_env(env)
        self.n_envs = base.num_envs
        if isinstance(base, DummyVecEnv):
            self._unwrapped = [e.unwrapped for e in base.envs]
            if all(is_mujoco(u) for u in self._unwrapped):
                self.mode = "direct"
                self._nq = int(self._unwrapped[0].model.nq)
                self.dim = self._nq + int(self._unwrapped[0].model.nv)
        elif allow_round_trip and _has_state_vector(base):
            try:
                first = base.env_method("state_vector", indices=[0])[0]
            except Exception:  # noqa: BLE001 - a worker that cannot answer: store nothing
                return
            self.mode = "env_method"
            self.dim = int(np.asarray(first).size)
        self._base = base

    @staticmethod
    def width(env: VecEnv | None, store_sim_state: bool | None) -> int:
        """
        How many simulator-state columns the memory keeps for ``env`` under ANQ's ``store_sim_state``:
        None (auto) only where reading is free (DummyVecEnv of MuJoCo envs), True also through
        SubprocVecEnv's pipes (an error where nothing can be read), False none.
        """
        if store_sim_state is False:
            return 0
        dim = SimStateReader(env, bool(store_sim_state)).dim
        if store_sim_state and dim == 0:
            raise ValueError("store_sim_state=True needs MuJoCo envs (their qpos, qvel); this env has none.")
        return dim

    def read_or_nan(self, dim: int) -> np.ndarray:
        """``read()``, or NaN rows (``(n_envs, dim)``: "not captured") where it gives no states of width ``dim``."""
        states = self.read()
        if states is None or states.shape[1] != dim:
            return np.full((self.env.num_envs if self.env is not None else 1, dim), np.nan)
        return states

    def read(self) -> np.ndarray | None:
        """``(n_envs, dim)`` float64 states, or None when this env has none."""
        if self.mode == "direct":
            states = np.empty((len(self._unwrapped), self.dim))
            for row, unwrapped in zip(states, self._unwrapped):
                data = unwrapped.data
                row[: self._nq] = data.qpos
                row[self._nq :] = data.qvel
            return states
        if self.mode == "env_method":
            return np.stack([np.asarray(s, dtype=np.float64).reshape(-1) for s in self._base.env_method("state_vector")])
        return None


def _has_state_vector(base: VecEnv) -> bool:
    try:
        return bool(base.has_attr("state_vector"))
    except Exception:  # noqa: BLE001 - a VecEnv that cannot answer has none
        return False


"""ANQ's memory as SB3's ``replay_buffer_class``: the key-value memory behind SB3's replay-buffer API."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecNormalize

from sb3_anq.memory.persistence import NonFiniteError
from sb3_anq.memory.storage import KeyValueMemory


class ANQMemory(KeyValueMemory, ReplayBuffer):
    """
    The :class:`~sb3_anq.memory.storage.KeyValueMemory` with SB3's replay-buffer constructor, ``add``
    and ``sample`` (it subclasses ``ReplayBuffer`` so that SB3's type checks pass, e.g. in
    ``load_replay_buffer``). ANQ itself appends through ``append``.

    :param buffer_size: capacity M in rows (paper: 500,000)
    :param observation_space: observation space (a ``Box``)
    :param action_space: action space (a ``Box``)
    :param device: torch device of the tensors returned by ``sample``
    :param n_envs: number of parallel envs
    :param optimize_memory_usage: not supported (must be False); accepted for SB3's signature
    :param handle_timeout_termination: accepted for SB3's signature; time-limit truncations are
        always stored in their own column and bootstrap, terminations do not
    :param memory_kwargs: ``hnsw_m``, ``ef_search``, ``ef_construction``, ``sim_state_dim`` of the memory
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        **memory_kwargs: Any,
    ):
        if optimize_memory_usage:
            raise ValueError("ANQMemory does not support optimize_memory_usage=True: every row keeps its own s_t+1.")
        # Not ReplayBuffer's constructor: it would allocate its own arrays. SB3 reads these attributes.
        self.buffer_size = int(buffer_size)
        self.observation_space, self.action_space = observation_space, action_space
        self.device = get_device(device)
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        super().__init__(buffer_size, get_obs_shape(observation_space), get_action_dim(action_space), n_envs, **memory_kwargs)

    @property
    def pos(self) -> int:  # type: ignore[override]
        """SB3's write position in the ring."""
        return self.next_key % self.capacity

    @property
    def full(self) -> bool:  # type: ignore[override]
        return self.next_key >= self.capacity

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's ``ReplayBuffer.add``: one row per env, truncation read from ``TimeLimit.truncated``."""
        done = np.asarray(done, dtype=bool).reshape(-1)
        truncated = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos], dtype=bool)
        self.append(obs, next_obs, action, reward, done & ~truncated, done & truncated)

    def append_step(
        self,
        obs: np.ndarray,
        new_obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
        first_timestep: int,
        unnormalize: Any = None,
        sim_states: np.ndarray | None = None,
    ) -> np.ndarray:
        """
        APPEND the rows of one VecEnv step, one per env (env i's row has timestep
        ``first_timestep + i``), with s_t+1 and the flags from ``step_transitions``. A NaN or inf
        from the env writes nothing and raises a ``ValueError`` naming the timestep and the env.
        """
        next_obs, terminated, truncated = step_transitions(new_obs, dones, infos, unnormalize)
        n_envs = len(dones)
        try:
            return self.append(obs, next_obs, actions, rewards, terminated=terminated, truncated=truncated,
                               env_indices=np.arange(n_envs), timesteps=np.arange(n_envs) + first_timestep,
                               sim_states=sim_states)
        except NonFiniteError as error:
            env_index = error.rows[0]  # one row per env: the row of the batch is the env index
            raise ValueError(
                f"the env returned a NaN or infinite {error.field} at timestep {first_timestep + env_index} "
                f"(env index {env_index}); the memory was left as it was before this step. "
                "Check the environment, or wrap it to sanitise its outputs."
            ) from None

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """SB3's ``ReplayBuffer.sample``: uniform over live rows, as torch tensors."""
        rows = self.get(self.sample_keys(batch_size), fields=("observation", "action", "next_observation", "terminated", "reward"))
        data = (
            self._normalize_obs(rows["observation"], env),
            rows["action"],
            self._normalize_obs(rows["next_observation"], env),
            rows["terminated"].astype(np.float32).reshape(-1, 1),
            self._normalize_reward(rows["reward"].reshape(-1, 1), env),
        )
        return ReplayBufferSamples(*tuple(map(self.to_torch, data)))  # type: ignore[arg-type]


def step_transitions(
    new_obs: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]], unnormalize: Any = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    ``(s_t+1, terminated, truncated)`` of the rows of one VecEnv step. Where an episode ended, the
    VecEnv's ``new_obs`` already holds the next episode's first observation: s_t+1 is the
    ``terminal_observation`` of its info (through ``unnormalize``, VecNormalize's, if given), and a
    ``TimeLimit.truncated`` ending is a truncation (it bootstraps), any other a termination.
    """
    dones = np.asarray(dones, dtype=bool)
    if not dones.any():  # most steps: nothing to patch (append copies the arrays anyway)
        return new_obs, dones, dones
    next_obs = np.array(new_obs, dtype=np.float32, copy=True)
    truncated = np.zeros(len(dones), dtype=bool)
    for i in np.flatnonzero(dones):
        truncated[i] = bool(infos[i].get("TimeLimit.truncated", False))
        terminal = infos[i].get("terminal_observation")
        if terminal is not None:
            next_obs[i] = terminal if unnormalize is None else unnormalize(terminal)
    return next_obs, dones & ~truncated, truncated

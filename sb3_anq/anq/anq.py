"""ANQ: Approximate Nearest-Neighbor Q Learning, as an SB3 off-policy algorithm."""

from __future__ import annotations

import ctypes
import hashlib
import io
import json
import os
import pathlib
import struct
import time
import zipfile
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecEnv

from sb3_anq.anq.policies import ANQPolicy, check_observation_space, contrastive_loss
from sb3_anq.common.memory import ANQMemory, NonFiniteError, sorted_positions
from sb3_anq.common.q_iteration import (
    AGGREGATIONS,
    LOWER_BOUNDS,
    NEIGHBOR_WEIGHTINGS,
    UNKNOWN_VALUES,
    discounted_returns,
    episode_returns,
    inverse_distance_weights,
    iterate_q,
)
from sb3_anq.explain.sim_state import SimStateReader

SelfANQ = TypeVar("SelfANQ", bound="ANQ")

#: Zip members that ANQ adds to SB3's save file (not ``*.pth``: SB3 reads those as state dicts).
MEMORY_MEMBER = "anq_memory.npz"
CHECKSUM_MEMBER = "anq_memory.sha256"
STATE_MEMBER = "anq_state.json"
FILE_FORMAT_VERSION = 1


class ANQ(OffPolicyAlgorithm):
    """
    Approximate Nearest-Neighbor Q Learning (ANQ), a white-box, memory-based algorithm for
    continuous control: "ANQ: Approximate Nearest-Neighbor Q Learning" (NeurIPS 2023 submission).
    There is no actor network; the policy is its memory of past transitions. Algorithm 1:

    - acting: embed s_t with the Sim-Encoder, SEARCH the ``n_neighbors`` nearest stored rows, take
      the stored action of the one with the highest q, add Gaussian noise (eq. 8-10);
    - every ``train_freq`` steps (a learning phase, ``train``): update the Sim-Encoder by
      contrastive learning on (s_t, s_t+1) pairs, re-embed every row, INDEX, SEARCH the neighbours
      of every row's s_t+1 once, iterate ``q = r + gamma * mean(q[neighbours])`` over all rows until
      the largest change is below ``q_tolerance`` (eq. 6-7), UPDATE the q column.

    New rows enter their first policy evaluation with q initialised to the discounted return of
    their episode from that row on (no bootstrap, the rest of an unfinished episode unknown). Any
    start converges to the same fixed point (the iteration is a gamma-contraction), but a start close
    to it needs far fewer sweeps than zeros; rows kept from earlier phases start from their last q.

    The defaults are the paper's settings (section 4.1) where it gives them: learning rate 3e-4,
    batch 512, Adam, memory of 500,000 rows, HNSW M=16 and ef=10, learning every 40,000 env steps,
    10 neighbours. Where it is silent the choice is documented below.

    :param policy: the policy (``"MlpPolicy"``, i.e. :class:`ANQPolicy`)
    :param env: the environment (Box observation and action spaces)
    :param learning_rate: Sim-Encoder learning rate (paper 3e-4); a float or a schedule
    :param buffer_size: memory capacity M in rows, oldest dropped first (paper 500,000)
    :param learning_starts: env steps of uniform random actions before the policy acts; the
        policy also acts randomly until the first learning phase has built an index
    :param batch_size: Sim-Encoder minibatch size (paper 512)
    :param gamma: discount factor, in [0, 1)
    :param train_freq: env steps (per env, SB3's unit) between learning phases (paper 40,000); a
        tuple ``(n, "episode")`` counts episodes instead
    :param gradient_steps: Sim-Encoder minibatches per learning phase (paper: not stated; 100)
    :param n_neighbors: neighbours retrieved per action choice and per value estimate (paper 10)
    :param noise_mean: mean of the Gaussian exploration noise, in scaled action units ([-1, 1])
    :param noise_std: standard deviation of that noise, scaled units (paper: not stated; 0.1)
    :param action_noise: an SB3 ``ActionNoise`` to use instead of the Gaussian one
    :param q_tolerance: stop the Q iteration when the largest change of a sweep is below this (> 0)
    :param max_q_iterations: at most this many sweeps per learning phase
    :param q_aggregation: how the neighbours' q form v(s_t+1): ``"mean"`` (paper, eq. 6), ``"max"``
        (optimistic) or ``"min"`` (pessimistic: a next state is worth its worst stored neighbour)
    :param q_lower_bound: ``"none"`` (paper: eq. 7 alone) or ``"trajectory"``: each sweep takes
        ``q = max(r + gamma v, G)`` with G the discounted return along the row's own stored
        trajectory to its last stored row, bootstrapped there by that row's q (the Monte-Carlo return
        where the episode terminated; GEM/MFEC-style). Moves reward back along a whole trajectory in
        one sweep; every q still comes from memory rows only. Not in the paper.
    :param min_similarity: None (paper: every retrieved neighbour counts) or a cosine similarity in
        [-1, 1]: in the policy evaluation, a neighbour of s_t+1 less similar than this to s_t+1 is
        "unknown" (a radius cut-off, as in NEC, CEC and C-PACE) and is valued by ``unknown_value``.
        The action choice is unchanged (it still ranks the retrieved neighbours by their q). Not in the paper.
    :param unknown_value: what an unknown neighbour is worth: ``"ignore"`` (left out of the mean; a
        next state with no known neighbour is worth 0) or ``"max"`` (optimism in the face of the
        unknown, C-PACE-style: the highest q in memory, recomputed every sweep, so that actions
        leading where the memory is sparse look good until that region is visited). Not in the paper.
    :param neighbor_weighting: how the neighbours of s_t+1 weigh in the mean of eq. (6):
        ``"uniform"`` (paper: the plain mean) or ``"inverse_distance"`` (NEC's kernel
        ``1 / (d**2 + kernel_delta)``, d the Euclidean distance between the unit-norm embeddings,
        ``d**2 = 2 - 2 cos``: closer neighbours count more). Needs ``q_aggregation="mean"``; combines
        with ``min_similarity`` (unknown neighbours are left out or valued first). Not in the paper.
    :param kernel_delta: the kernel's ``delta`` (> 0) for ``neighbor_weighting="inverse_distance"``:
        an exact duplicate of s_t+1 (its own successor row, usually) weighs ``1 / kernel_delta``, so a
        small delta makes v(s_t+1) follow the row's own trajectory; NEC uses 1e-3 on unnormalised
        embeddings. Default 0.01.
    :param noise_std_final: None (paper: constant noise) or the ``noise_std`` reached at the end of
        the ``learn()`` budget, decayed linearly and stepped at each learning phase. Not in the paper.
    :param online_writes: False (paper: rows become searchable at the next learning phase) or True:
        at the end of each episode its new rows are embedded with the current Sim-Encoder, given
        their discounted return as q (bootstrapped at a time-limit truncation by the mean q of the
        final state's neighbours; 0 after a termination) and inserted into the HNSW index, so that
        the policy can choose them before the next phase (MFEC/NEC-style episodic writes). The next
        phase re-evaluates them like every row. With several envs, rows enter the index in key
        order: those after the first row of an episode still running wait for its end. Not in the paper.
    :param softmax_temperature: None (paper: act on the neighbour with the highest q, eq. 9) or a
        temperature in q units: while exploring (collecting in ``learn()``, or ``predict`` with
        ``deterministic=False``) the neighbour is drawn with probability proportional to
        ``exp(q / softmax_temperature)`` (Boltzmann exploration over the stored actions, as in CEC
        and MEMEC), then the Gaussian noise is added as usual. Deterministic actions, evaluation and
        explanations keep the argmax. Not in the paper.
    :param hnsw_m: HNSW graph degree (paper 16)
    :param ef_search: HNSW efSearch (paper "ef" 10)
    :param ef_construction: HNSW efConstruction (paper: not stated; FAISS's default is 40). 16
        builds the index about twice as fast at the same recall on the learned embeddings (0.988
        recall@10 on Hopper at 500k rows, 0.986 with 40); 40 reproduces FAISS's default
    :param search_from_successor: in the learning phase, start the neighbour search of a row's
        s_t+1 that is stored as the next row's s_t from that row's node at the graph's bottom level
        instead of from the top (about 40% less search time; recall@10 0.990 against 0.988 on
        Hopper at 500k rows). False: the plain HNSW search of every s_t+1
    :param normalize_observations: standardise the Sim-Encoder's inputs with the mean and std of
        the memory's observations, recomputed at each learning phase (not in the paper: False).
        With ``VecNormalize`` this is redundant.
    :param store_sim_state: keep the simulator state (MuJoCo qpos, qvel) of s_t in every memory row,
        so that retrieved states can be rendered (``sb3_anq.explain``). None: on for MuJoCo envs in a
        DummyVecEnv (free), off for SubprocVecEnv (a pipe round trip per step); True: on for both
    :param replay_buffer_class: the memory class (default :class:`ANQMemory`)
    :param replay_buffer_kwargs: extra arguments of the memory
    :param policy_kwargs: arguments of the policy (``net_arch``, ``embedding_dim``, ``temperature``, ...)
    :param stats_window_size: episodes averaged in the rollout logs
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param verbose: 0 none, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device of the Sim-Encoder (``"auto"``: CUDA when available)
    :param _init_setup_model: whether to build the networks and memory at creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": ANQPolicy}
    policy: ANQPolicy
    replay_buffer: ANQMemory

    def __init__(
        self,
        policy: str | type[ANQPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 500_000,
        learning_starts: int = 0,
        batch_size: int = 512,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 40_000,
        gradient_steps: int = 100,
        n_neighbors: int = 10,
        noise_mean: float = 0.0,
        noise_std: float = 0.1,
        action_noise: ActionNoise | None = None,
        q_tolerance: float = 0.01,
        max_q_iterations: int = 1000,
        q_aggregation: str = "mean",
        q_lower_bound: str = "none",
        min_similarity: float | None = None,
        unknown_value: str = "ignore",
        neighbor_weighting: str = "uniform",
        kernel_delta: float = 0.01,
        noise_std_final: float | None = None,
        online_writes: bool = False,
        softmax_temperature: float | None = None,
        hnsw_m: int = 16,
        ef_search: int = 10,
        ef_construction: int = 16,
        search_from_successor: bool = True,
        normalize_observations: bool = False,
        store_sim_state: bool | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau=1.0,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class or ANQMemory,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=False,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
            support_multi_env=True,
        )
        self.n_neighbors = n_neighbors
        self.noise_mean = noise_mean
        self.noise_std = noise_std
        self.q_tolerance = q_tolerance
        self.max_q_iterations = max_q_iterations
        self.q_aggregation = q_aggregation
        self.q_lower_bound = q_lower_bound
        self.min_similarity = min_similarity
        self.unknown_value = unknown_value
        self.neighbor_weighting = neighbor_weighting
        self.kernel_delta = kernel_delta
        self.noise_std_final = noise_std_final
        self.online_writes = bool(online_writes)
        self.softmax_temperature = softmax_temperature
        self._own_noise = action_noise is None  # ANQ builds its NormalActionNoise(noise_mean, noise_std)
        self.hnsw_m = hnsw_m
        self.ef_search = ef_search
        self.ef_construction = ef_construction
        self.search_from_successor = search_from_successor
        self.normalize_observations = normalize_observations
        self.store_sim_state = store_sim_state
        # Env steps (per env) collected since the last learning phase: learning phases fall on
        # multiples of train_freq however learn() calls are split, so resumed training is exact.
        self._steps_since_learning = 0
        self._n_learning_phases = 0
        self._evaluated_next_key = 0  # rows with a key from here on have not been evaluated yet
        self._check_hyperparameters()
        if _init_setup_model:
            self._setup_model()

    def _check_hyperparameters(self) -> None:
        def need(condition: bool, message: str) -> None:
            if not condition:
                raise ValueError(message)

        need(int(self.n_neighbors) >= 1, f"n_neighbors must be at least 1, got {self.n_neighbors}.")
        need(int(self.batch_size) >= 1, f"batch_size must be at least 1, got {self.batch_size}.")
        need(
            int(self.buffer_size) >= int(self.batch_size),
            f"buffer_size ({self.buffer_size}) must be at least batch_size ({self.batch_size}).",
        )
        need(
            int(self.n_neighbors) <= int(self.buffer_size),
            f"n_neighbors ({self.n_neighbors}) cannot exceed the memory size buffer_size ({self.buffer_size}).",
        )
        need(0.0 <= float(self.gamma) < 1.0, f"gamma must lie in [0, 1), got {self.gamma}.")
        need(float(self.noise_std) >= 0.0, f"noise_std (sigma of the exploration noise) must be >= 0, got {self.noise_std}.")
        need(float(self.q_tolerance) > 0.0, f"q_tolerance must be > 0, got {self.q_tolerance}.")
        need(int(self.max_q_iterations) >= 1, f"max_q_iterations must be at least 1, got {self.max_q_iterations}.")
        need(int(self.gradient_steps) >= 0, f"gradient_steps must be >= 0, got {self.gradient_steps}.")
        need(self.q_aggregation in AGGREGATIONS, f"q_aggregation must be one of {AGGREGATIONS}, got {self.q_aggregation!r}.")
        need(self.q_lower_bound in LOWER_BOUNDS, f"q_lower_bound must be one of {LOWER_BOUNDS}, got {self.q_lower_bound!r}.")
        need(
            self.min_similarity is None or -1.0 <= float(self.min_similarity) <= 1.0,
            f"min_similarity must be None (every neighbour counts) or a cosine similarity in [-1, 1], got {self.min_similarity}.",
        )
        need(self.unknown_value in UNKNOWN_VALUES, f"unknown_value must be one of {UNKNOWN_VALUES}, got {self.unknown_value!r}.")
        need(
            self.unknown_value == "ignore" or self.min_similarity is not None,
            f"unknown_value={self.unknown_value!r} needs min_similarity (which neighbours are unknown).",
        )
        need(
            self.neighbor_weighting in NEIGHBOR_WEIGHTINGS,
            f"neighbor_weighting must be one of {NEIGHBOR_WEIGHTINGS}, got {self.neighbor_weighting!r}.",
        )
        need(
            self.neighbor_weighting == "uniform" or self.q_aggregation == "mean",
            f"neighbor_weighting={self.neighbor_weighting!r} weighs a mean: it needs q_aggregation='mean', got {self.q_aggregation!r}.",
        )
        need(float(self.kernel_delta) > 0.0, f"kernel_delta must be > 0, got {self.kernel_delta}.")
        need(
            self.noise_std_final is None or float(self.noise_std_final) >= 0.0,
            f"noise_std_final must be None (constant noise) or >= 0, got {self.noise_std_final}.",
        )
        need(
            self.softmax_temperature is None or float(self.softmax_temperature) > 0.0,
            f"softmax_temperature must be None (the argmax of eq. 9) or > 0 (in q units), got {self.softmax_temperature}.",
        )
        need(int(self.learning_starts) >= 0, f"learning_starts must be >= 0, got {self.learning_starts}.")
        freq = self.train_freq.frequency if isinstance(self.train_freq, TrainFreq) else self.train_freq
        freq = freq[0] if isinstance(freq, tuple) else freq
        need(int(freq) >= 1, f"train_freq must be at least 1, got {freq}.")
        for name in ("hnsw_m", "ef_search", "ef_construction"):
            need(int(getattr(self, name)) >= 1, f"{name} must be at least 1, got {getattr(self, name)}.")

    @staticmethod
    def _check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """Raise a ``ValueError`` that names the space ANQ cannot take, and what to do instead."""
        if not isinstance(action_space, spaces.Box):
            raise ValueError(
                f"ANQ acts in continuous action spaces only: it needs a gymnasium.spaces.Box action space, got "
                f"{action_space}. For Discrete, MultiDiscrete or MultiBinary actions use an algorithm made for them "
                "(e.g. DQN or PPO); combine a Dict or Tuple of continuous actions into one Box with an "
                "action wrapper around the env."
            )
        if not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
            raise ValueError(
                f"ANQ stores actions scaled to [-1, 1] and needs finite action bounds, got {action_space}. "
                "Give the env's action space finite bounds (e.g. gymnasium.wrappers.RescaleAction)."
            )
        check_observation_space(observation_space)

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        # Checked here, before SB3 wraps the env (e.g. transposes images) and asserts on its spaces:
        # SB3 calls this at construction, in load and in set_env, always before its own checks.
        ANQ._check_spaces(env.observation_space, env.action_space)
        return OffPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    def _setup_model(self) -> None:
        self._check_hyperparameters()
        self.replay_buffer_kwargs = {
            "hnsw_m": self.hnsw_m,
            "ef_search": self.ef_search,
            "ef_construction": self.ef_construction,
            **(self.replay_buffer_kwargs or {}),
        }
        if "sim_state_dim" not in self.replay_buffer_kwargs:  # a loaded model keeps its saved width
            # None (auto): only where reading it is free (DummyVecEnv); True: also via SubprocVecEnv's pipes
            dim = SimStateReader(self.env, bool(self.store_sim_state)).dim if self.store_sim_state is not False else 0
            if self.store_sim_state and dim == 0:
                raise ValueError("store_sim_state=True needs MuJoCo envs (their qpos, qvel); this env has none.")
            self.replay_buffer_kwargs["sim_state_dim"] = dim
        super()._setup_model()
        if self.noise_std_final is not None and not self._own_noise:
            raise ValueError(
                "noise_std_final decays ANQ's own Gaussian noise (noise_std); it cannot schedule a user's "
                f"action_noise ({type(self.action_noise).__name__}). Pass one or the other."
            )
        if self.action_noise is None and (self.noise_std > 0 or self.noise_std_final is not None):
            action_dim = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
            self.action_noise = NormalActionNoise(
                mean=np.full(action_dim, self.noise_mean, dtype=np.float32),
                sigma=np.full(action_dim, self.noise_std, dtype=np.float32),
            )
        self._attach_memory()

    def _attach_memory(self) -> None:
        self.policy.memory = self.replay_buffer
        self.policy.n_neighbors = int(self.n_neighbors)
        self.policy.softmax_temperature = None if self.softmax_temperature is None else float(self.softmax_temperature)
        self.policy.action_noise = self.action_noise

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer`` (a pickled memory), then the policy searches the loaded memory."""
        super().load_replay_buffer(path, truncate_last_traj)
        self._attach_memory()

    @property
    def memory(self) -> ANQMemory:
        """The key-value memory (the same object as ``replay_buffer``)."""
        return self.replay_buffer

    # ------------------------------------------------------------------ collecting
    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < learning_starts or not self.replay_buffer.is_indexed:
            unscaled = np.array([self.action_space.sample() for _ in range(n_envs)])
            scaled = self.policy.scale_action(unscaled)
        else:
            assert self._last_obs is not None, "self._last_obs was not set"
            scaled, _, _, _ = self.policy.choose(self._last_obs, explore=True)  # type: ignore[arg-type]
            if action_noise is not None:  # eq. (10): added once, here
                scaled = scaled + action_noise()
                np.minimum(scaled, 1.0, out=scaled)  # np.clip, in fewer microseconds
                np.maximum(scaled, -1.0, out=scaled)
        if getattr(self.replay_buffer, "sim_state_dim", 0):  # the state of s_t: env.step comes right after this
            self._last_sim_states = self._read_sim_states()
        return self.policy.unscale_action(scaled), scaled

    def _read_sim_states(self) -> np.ndarray:
        reader = getattr(self, "_sim_state_reader", None)
        if reader is None or reader.env is not self.env:
            reader = self._sim_state_reader = SimStateReader(self.env, bool(self.store_sim_state))
        states = reader.read()
        if states is None or states.shape[1] != self.replay_buffer.sim_state_dim:
            # NaN marks "not captured" (e.g. an env without MuJoCo behind a model that stored states)
            return np.full((self.env.num_envs, self.replay_buffer.sim_state_dim), np.nan)  # type: ignore[union-attr]
        return states

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # The memory keeps the unnormalised observations and rewards (as SB3's buffers do).
        if self._vec_normalize_env is not None:
            new_obs_ = self._vec_normalize_env.get_original_obs()
            reward_ = self._vec_normalize_env.get_original_reward()
        else:
            self._last_original_obs, new_obs_, reward_ = self._last_obs, new_obs, reward
        dones = np.asarray(dones, dtype=bool)
        n_envs = len(dones)
        env_indices = np.arange(n_envs)
        if dones.any():
            next_obs = np.array(new_obs_, dtype=np.float32, copy=True)
            truncated = np.zeros(n_envs, dtype=bool)
            for i, done in enumerate(dones):
                truncated[i] = bool(done and infos[i].get("TimeLimit.truncated", False))
                if done and infos[i].get("terminal_observation") is not None:
                    terminal = infos[i]["terminal_observation"]
                    if self._vec_normalize_env is not None:
                        terminal = self._vec_normalize_env.unnormalize_obs(terminal)
                    next_obs[i] = terminal
            terminated = dones & ~truncated
        else:  # no episode ended (most steps): nothing to patch, append copies the arrays anyway
            next_obs, terminated, truncated = new_obs_, dones, dones
        try:
            keys = replay_buffer.append(  # type: ignore[attr-defined]
                self._last_original_obs,
                next_obs,
                buffer_action,
                reward_,
                terminated=terminated,
                truncated=truncated,
                env_indices=env_indices,
                timesteps=env_indices + (self.num_timesteps - n_envs + 1),
                sim_states=getattr(self, "_last_sim_states", None),
            )
        except NonFiniteError as error:
            env_index = error.rows[0]  # one row per env: the row of the batch is the env index
            timestep = self.num_timesteps - len(dones) + 1 + env_index  # that row's timestep, as stored
            raise ValueError(
                f"the env returned a NaN or infinite {error.field} at timestep {timestep} "
                f"(env index {env_index}); the memory was left as it was before this step. "
                "Check the environment, or wrap it to sanitise its outputs."
            ) from None
        if self.online_writes:
            self._write_online(keys, dones, terminated, next_obs)
        self._last_obs = new_obs  # type: ignore[assignment]
        if self._vec_normalize_env is not None:
            self._last_original_obs = new_obs_

    def _write_online(self, keys: np.ndarray, dones: np.ndarray, terminated: np.ndarray, next_obs: np.ndarray) -> None:
        """``online_writes``: value, embed and index the rows of the episodes that ended at this step."""
        memory, capacity = self.replay_buffer, self.replay_buffer.capacity
        if not dones.any() or not memory.is_indexed:
            return
        cursor = int(memory.index_keys[-1]) + 1 if len(memory.index_keys) else 0  # rows from here are not indexed
        for i in np.flatnonzero(dones):
            episode = memory.episode_keys(int(keys[i]))
            tail = 0.0
            if not terminated[i]:  # a time-limit truncation bootstraps, as in the Q iteration
                embedding = self.policy.embed(self._encoder_inputs(next_obs[i : i + 1]))
                found = memory.search(embedding, self.n_neighbors, normalized=True)[0][0]
                found = found[found >= 0]
                tail = float(memory.q_values[found % capacity].mean()) if len(found) else 0.0
            new = episode >= cursor
            if new.any():
                returns = discounted_returns(memory.rewards[episode % capacity], self.gamma, tail)
                fresh = episode[new]
                memory.set_embeddings(fresh, self.policy.embed(self._encoder_inputs(memory.observations[fresh % capacity])))
                memory.update(fresh, returns[new])
        # Index in key order up to the first row of an episode still running (all rows before it are done).
        upto = min([memory.running_episode_first_key(j) for j in range(len(dones))], default=memory.next_key)
        memory.extend_index(np.arange(cursor, upto))

    # ------------------------------------------------------------------ the learning loop
    def learn(
        self: SelfANQ,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "ANQ",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfANQ:
        total_timesteps, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        self._attach_memory()  # _setup_learn may have vectorised the action noise
        callback.on_training_start(locals(), globals())
        assert self.env is not None and isinstance(self.train_freq, TrainFreq)
        per_step = self.train_freq.unit == TrainFrequencyUnit.STEP
        while self.num_timesteps < total_timesteps:
            train_freq = self.train_freq
            if per_step:
                # Stop at the next learning phase or at the end of the budget, whichever comes first.
                remaining = -(-(total_timesteps - self.num_timesteps) // self.env.num_envs)
                until_phase = self.train_freq.frequency - self._steps_since_learning
                train_freq = TrainFreq(max(1, min(remaining, until_phase)), TrainFrequencyUnit.STEP)
            rollout = self.collect_rollouts(
                self.env,
                train_freq=train_freq,
                action_noise=self.action_noise,
                callback=callback,
                learning_starts=self.learning_starts,
                replay_buffer=self.replay_buffer,
                log_interval=log_interval,
            )
            if per_step:
                self._steps_since_learning += rollout.episode_timesteps // self.env.num_envs
                phase_due = self._steps_since_learning >= self.train_freq.frequency
            else:
                phase_due = True
            if not rollout.continue_training:
                break
            if phase_due and self.num_timesteps > self.learning_starts and len(self.replay_buffer) > 0:
                self._steps_since_learning = 0
                self.train(gradient_steps=self.gradient_steps, batch_size=self.batch_size)
        callback.on_training_end()
        return self

    def _encoder_inputs(self, observations: np.ndarray) -> np.ndarray:
        """Stored (unnormalised) observations as the policy sees them: through VecNormalize if used."""
        if self._vec_normalize_env is not None:
            return self._vec_normalize_env.normalize_obs(observations)  # type: ignore[return-value]
        return observations

    def _search_next_states(
        self, next_embeddings: np.ndarray, terminated: np.ndarray, entry_keys: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Keys ``(n, n_neighbors)`` of the neighbours of each row's s_t+1 (-1: none) and their cosine
        similarities to it (-inf: none). A terminal s_t+1
        has no value (eq. 7 does not bootstrap there): no search. ``entry_keys``: the row whose s_t
        is this s_t+1 (-1: none stored); with ``search_from_successor`` the search starts from its
        node in the graph.
        """
        memory = self.replay_buffer
        neighbor_keys = np.full((len(next_embeddings), self.n_neighbors), -1, dtype=np.int64)
        neighbor_sims = np.full((len(next_embeddings), self.n_neighbors), -np.inf, dtype=np.float32)
        needed = ~np.asarray(terminated, dtype=bool)
        from_successor = needed & (entry_keys >= 0) if self.search_from_successor else np.zeros(len(needed), dtype=bool)
        plain = needed & ~from_successor
        if plain.any():
            neighbor_keys[plain], neighbor_sims[plain] = memory.search(next_embeddings[plain], self.n_neighbors, normalized=True)
        if from_successor.any():
            neighbor_keys[from_successor], neighbor_sims[from_successor] = memory.search(
                next_embeddings[from_successor], self.n_neighbors, normalized=True, entry_keys=entry_keys[from_successor]
            )
        return neighbor_keys, neighbor_sims

    def train(self, gradient_steps: int, batch_size: int = 512) -> None:
        """One learning phase of Algorithm 1 over the whole memory."""
        memory, policy = self.replay_buffer, self.policy
        timings: dict[str, float] = {}
        memory.trim()
        if self.normalize_observations:
            inputs = self._encoder_inputs(memory.observations[memory.live_keys() % memory.capacity])
            policy.encoder.set_input_statistics(inputs.mean(axis=0), inputs.std(axis=0))

        # 1. Sim-Encoder: eq. (4), contrastive learning with s_t+1 as the positive of s_t.
        tic = time.perf_counter()
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            slots = memory.sample_slots(batch_size)
            obs = th.as_tensor(self._encoder_inputs(memory.observations[slots]), device=self.device)
            next_obs = th.as_tensor(self._encoder_inputs(memory.next_observations[slots]), device=self.device)
            loss = contrastive_loss(policy.encoder(obs), policy.encoder(next_obs), policy.temperature)
            policy.optimizer.zero_grad()
            loss.backward()
            policy.optimizer.step()
            losses.append(loss.item())
        policy.set_training_mode(False)
        timings["encoder_update"] = time.perf_counter() - tic

        # 2. Re-embed every row (e_t for SEARCH, e_t+1 for the value of s_t+1), then INDEX.
        tic = time.perf_counter()
        keys = memory.live_keys()
        slots = keys % memory.capacity
        embeddings = policy.embed(self._encoder_inputs(memory.observations[slots]))
        # s_t+1 of a row is s_t of the next row of its episode: reuse that embedding (checked, not assumed).
        successors = memory.successor_positions(keys)
        reuse = successors >= 0
        reuse[reuse] = (memory.next_observations[slots[reuse]] == memory.observations[slots[successors[reuse]]]).all(
            axis=tuple(range(1, memory.observations.ndim))
        )
        next_embeddings = np.empty_like(embeddings)
        next_embeddings[reuse] = embeddings[successors[reuse]]
        next_embeddings[~reuse] = policy.embed(self._encoder_inputs(memory.next_observations[slots[~reuse]]))
        memory.set_embeddings(keys, embeddings)
        timings["encode"] = time.perf_counter() - tic
        tic = time.perf_counter()
        memory.index()
        timings["index"] = time.perf_counter() - tic

        # 3. SEARCH the neighbours of every s_t+1, once per phase. A terminal s_t+1 has no value
        # (eq. 7 does not bootstrap there): no search. Where s_t+1 is the next row's s_t, its search
        # can start from that row's own node in the graph (search_from_successor).
        tic = time.perf_counter()
        entry_keys = np.where(reuse, keys[np.maximum(successors, 0)], -1)
        neighbor_keys, neighbor_sims = self._search_next_states(next_embeddings, memory.terminated[slots], entry_keys)
        neighbor_rows = np.where(neighbor_keys >= 0, sorted_positions(keys, neighbor_keys), -1)
        optimistic = None
        if self.min_similarity is not None:  # radius cut-off: far neighbours are unknown
            searched = neighbor_rows >= 0
            unknown = searched & (neighbor_sims < float(self.min_similarity))
            self.logger.record("train/unknown_neighbors", float(unknown.sum() / max(int(searched.sum()), 1)))
            if self.unknown_value == "ignore":
                neighbor_rows[unknown] = -1
            else:
                optimistic = unknown
        weights = None
        if self.neighbor_weighting == "inverse_distance":  # NEC's kernel; left-out neighbours are -1 rows
            weights = inverse_distance_weights(neighbor_sims, float(self.kernel_delta))
        timings["search"] = time.perf_counter() - tic

        # 4. Policy evaluation in memory, eq. (6)-(7), iterated to convergence; then UPDATE.
        tic = time.perf_counter()
        trajectory = self.q_lower_bound == "trajectory"
        q_init = memory.q_values[slots].copy()
        new_rows = keys >= self._evaluated_next_key  # not yet in any policy evaluation
        if new_rows.any():
            returns = episode_returns(
                memory.episode_ids[slots], memory.episode_steps[slots], memory.rewards[slots], memory.terminated[slots], self.gamma
            )
            q_init[new_rows] = returns[new_rows]
        result = iterate_q(
            memory.rewards[slots],
            memory.terminated[slots],
            neighbor_rows,
            q_init,
            gamma=self.gamma,
            tolerance=self.q_tolerance,
            max_iterations=self.max_q_iterations,
            aggregation=self.q_aggregation,
            successors=successors if trajectory else None,
            optimistic=optimistic,
            weights=weights,
        )
        memory.update(keys, result.q_values)
        self._evaluated_next_key = memory.next_key
        timings["q_iteration"] = time.perf_counter() - tic

        if self.noise_std_final is not None and isinstance(self.action_noise, NormalActionNoise):
            # Linear decay over the learn() budget, stepped at each learning phase.
            sigma = self.noise_std_final + (self.noise_std - self.noise_std_final) * self._current_progress_remaining
            self.action_noise._sigma[:] = sigma
            self.logger.record("train/noise_std", float(sigma))
        self._n_updates += gradient_steps
        self._n_learning_phases += 1
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/learning_phases", self._n_learning_phases)
        if losses:
            self.logger.record("train/contrastive_loss", float(np.mean(losses)))
        self.logger.record("train/q_iterations", result.n_iterations)
        self.logger.record("train/q_max_change", result.max_change)
        self.logger.record("train/q_converged", int(result.converged))
        self.logger.record("train/memory_size", len(memory))
        self.logger.record("train/mean_q", float(np.mean(result.q_values)))
        for name, seconds in timings.items():
            self.logger.record(f"time/learn_{name}_s", seconds)
        _release_free_heap()

    # ------------------------------------------------------------------ explaining
    def explain(self, observation: np.ndarray) -> Any:
        """
        Why does the deterministic policy take its action in ``observation``? Returns an
        :class:`~sb3_anq.explain.Explanation` (a list of them for a batch) holding the action,
        exactly ``predict(observation, deterministic=True)``, and the retrieved memory rows it came
        from, best first. Takes what ``predict`` takes. Before the first index exists the action is
        random and the explanation says so (``random=True``, no evidence).
        """
        from sb3_anq.explain.explanation import explain

        return explain(self.policy, observation)

    def forget(self, keys: Any) -> np.ndarray:
        """
        Remove evidence from the policy: drop the memory rows ``keys`` (or, given a boolean mask over
        ``memory.live_keys()``, the rows it marks) and re-index, so the next choice no longer sees
        them. Their q values' influence on other rows goes at the next learning phase.

        :return: the keys dropped
        """
        live = self.replay_buffer.live_keys()
        keys = np.asarray(keys)
        if keys.dtype == bool:
            if keys.shape != live.shape:
                raise ValueError(f"a mask for forget must have one entry per live row ({live.shape}), got {keys.shape}.")
            keys = live[keys]
        elif keys.size and not np.issubdtype(keys.dtype, np.integer):
            raise ValueError(f"forget takes integer keys or a boolean mask, got dtype {keys.dtype}.")
        keys = np.unique(keys.astype(np.int64).reshape(-1))
        if len(keys):
            self.replay_buffer.forget(keys)
        return keys

    # ------------------------------------------------------------------ saving and loading
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_sim_state_reader", "_last_sim_states"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """
        Save the model and its memory (rows, q values, FAISS index) in one zip file. The write is
        atomic: a temporary file beside it (``.<name>.tmp-<pid>``) is filled and fsynced, then
        renamed over ``path``, so a crash or a kill during save leaves any previous file intact. A
        process killed mid-save leaves its temporary file behind; nothing reads it, it can be deleted.
        """
        buffer = io.BytesIO()
        super().save(buffer, exclude=exclude, include=include)
        memory_bytes = self.replay_buffer.to_bytes() if self.replay_buffer is not None else b""
        state = {
            "format_version": FILE_FORMAT_VERSION,
            "rng": _rng_state(),
            "action_space_rng": _bit_generator_state(self.action_space),
        }
        with zipfile.ZipFile(buffer, mode="a") as archive:
            archive.writestr(MEMORY_MEMBER, memory_bytes)
            archive.writestr(CHECKSUM_MEMBER, hashlib.sha256(memory_bytes).hexdigest())
            archive.writestr(STATE_MEMBER, json.dumps(state))
        data = buffer.getvalue()
        if isinstance(path, io.BufferedIOBase):
            path.write(data)
            return
        path = pathlib.Path(path)
        if path.suffix == "":
            path = path.with_suffix(".zip")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            with open(tmp, "wb") as file:
                file.write(data)
                file.flush()
                os.fsync(file.fileno())
            os.replace(tmp, path)
            _fsync_directory(path.parent)  # the rename itself survives a power cut too
        finally:
            if tmp.exists():
                tmp.unlink()

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfANQ],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfANQ:
        """
        Load a model saved by :meth:`save`, memory included. A file that is truncated, damaged (every
        zip member's CRC-32 and the memory's SHA-256 are checked), not an ANQ file, of another format
        version, or given with an env whose spaces differ raises a ``ValueError`` naming the file.

        Resuming: with the same env object, ``force_reset=False`` and then
        ``learn(m, reset_num_timesteps=False)``, training on the CPU continues bit for bit as if it
        had not stopped (memory, index, q values, Sim-Encoder, Adam and the numpy, torch and
        action-space RNG states are in the file). Not in the file: the env itself (its state and
        RNG: a fresh env gives a different future), VecNormalize statistics (``VecNormalize.save``),
        Python's ``random`` and CUDA RNG states, which ANQ does not draw from.
        """
        raw = _read_bytes(path)
        memory_bytes, state = _read_anq_members(raw, path)
        try:
            model = super().load(
                io.BytesIO(raw),
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
        except (KeyError, ValueError, RuntimeError) as error:  # e.g. an env whose spaces differ
            raise ValueError(f"cannot load {path}: {error}") from error
        try:
            model.replay_buffer.load_bytes(memory_bytes)
        except (KeyError, ValueError, OSError, zipfile.BadZipFile) as error:
            raise ValueError(f"cannot load {path}: its memory does not fit this model: {error}") from error
        model._attach_memory()
        _set_rng_state(state["rng"])
        _set_bit_generator_state(model.action_space, state.get("action_space_rng"))
        return model


def _release_free_heap() -> None:
    """
    Hand the heap memory freed by the learning phase (its temporary arrays, the old index) back to
    the OS where glibc allows it: without it the resident size settles about 17% higher
    (605 against 517 MiB, Hopper, 100k rows, 1 thread). Does nothing elsewhere.
    """
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            _MALLOC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM: Any = None


def _read_bytes(path: str | pathlib.Path | io.BufferedIOBase) -> bytes:
    if isinstance(path, (io.BufferedIOBase, io.RawIOBase)) or hasattr(path, "read"):
        return path.read()  # type: ignore[union-attr]
    path = pathlib.Path(path)
    if not path.exists() and path.suffix != ".zip" and path.with_suffix(path.suffix + ".zip").exists():
        path = path.with_suffix(path.suffix + ".zip")
    if not path.exists():
        raise FileNotFoundError(f"no ANQ model at {path}")
    return path.read_bytes()


def _read_anq_members(raw: bytes, path: Any) -> tuple[bytes, dict[str, Any]]:
    """
    ANQ's members of a model file, once the file is known to be whole: every member passes its
    zip CRC-32, the format version is this one's and the memory matches its SHA-256.
    """
    damaged = "(truncated or corrupted?); it cannot be loaded: use an earlier copy of the model."
    if not _ends_with_its_directory(raw):
        raise ValueError(f"{path} is not an ANQ model file: not a readable zip archive {damaged}")
    try:
        archive = zipfile.ZipFile(io.BytesIO(raw))
    except Exception:  # zipfile raises several types on a damaged directory; any of them means the same
        raise ValueError(f"{path} is not an ANQ model file: not a readable zip archive {damaged}") from None
    with archive:
        names = set(archive.namelist())
        missing = {MEMORY_MEMBER, CHECKSUM_MEMBER, STATE_MEMBER, "data"} - names
        if missing:
            raise ValueError(
                f"{path} is not an ANQ model file: it lacks {sorted(missing)} (a model of another algorithm, "
                "one saved by something other than ANQ.save, or a damaged file). Load it with the class that saved it."
            )
        try:
            bad_member = archive.testzip()  # reads every member: a flipped byte anywhere fails its CRC
            memory_bytes = archive.read(MEMORY_MEMBER)
            checksum = archive.read(CHECKSUM_MEMBER).decode().strip()
            state = json.loads(archive.read(STATE_MEMBER).decode())
        except Exception as error:  # zlib, zipfile, unicode, json: a damaged member can raise any of them
            raise ValueError(f"{path} is corrupted ({type(error).__name__}: {error}) {damaged}") from None
    if bad_member is not None:
        raise ValueError(f"{path} is corrupted: its member {bad_member!r} fails its CRC check {damaged}")
    if not isinstance(state, dict):
        raise ValueError(f"{path} is corrupted: {STATE_MEMBER} does not hold a JSON object {damaged}")
    version = state.get("format_version")
    if version != FILE_FORMAT_VERSION:
        raise ValueError(
            f"{path} was written in ANQ file format {version!r}; this sb3-anq reads format {FILE_FORMAT_VERSION} "
            "only. Load it with the sb3-anq version that saved it."
        )
    if hashlib.sha256(memory_bytes).hexdigest() != checksum:
        raise ValueError(f"{path} is corrupted: the memory does not match its SHA-256 checksum {damaged}")
    return memory_bytes, state


def _ends_with_its_directory(raw: bytes) -> bool:
    """
    Whether the zip's central directory ends where its end record begins, and that record where the
    file ends. A cut-off model file fails this; without the check zipfile may read a prefix of it as
    one of the zips nested inside (``policy.pth``, the memory's ``.npz``).
    """
    position = raw.rfind(b"PK\x05\x06", max(0, len(raw) - 22 - 65_535))
    if position < 0 or len(raw) - position < 22:
        return False
    directory_size, directory_offset, comment_length = struct.unpack("<IIH", raw[position + 12 : position + 22])
    if position + 22 + comment_length != len(raw):
        return False
    if 0xFFFFFFFF in (directory_size, directory_offset):  # zip64 (over 4 GiB): left to zipfile's checks
        return True
    return directory_offset + directory_size == position


def _fsync_directory(directory: pathlib.Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. Windows cannot open a directory: the rename is as durable as the OS makes it
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _rng_state() -> dict[str, Any]:
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # type: ignore[misc]
    return {
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        "torch": th.get_rng_state().tolist(),
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    th.set_rng_state(th.tensor(state["torch"], dtype=th.uint8))


def _bit_generator_state(space: spaces.Space) -> dict[str, Any] | None:
    rng = getattr(space, "_np_random", None)
    if rng is None:
        return None
    return json.loads(json.dumps(rng.bit_generator.state, default=int))


def _set_bit_generator_state(space: spaces.Space, state: dict[str, Any] | None) -> None:
    if state is not None:
        space.np_random.bit_generator.state = state

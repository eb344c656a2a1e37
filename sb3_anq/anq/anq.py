"""ANQ: Approximate Nearest-Neighbor Q Learning, as an SB3 off-policy algorithm."""

from __future__ import annotations

import contextlib
import io
import pathlib
import time
import warnings
from collections.abc import Iterator
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecEnv

from sb3_anq.anq.acting import ActingRule
from sb3_anq.anq.checks import check_hyperparameters, check_optimizer_state, check_policy, check_spaces, warn_if_no_phase_can_run
from sb3_anq.anq.policies import ANQPolicy, contrastive_loss
from sb3_anq.common import save_util
from sb3_anq.common.noise import step_noise_schedule, with_noise_stream
from sb3_anq.common.q_iteration import QIterationResult, iterate_q
from sb3_anq.common.sim_state import SimStateReader
from sb3_anq.common.utils import release_free_heap
from sb3_anq.explain.explanation import Explanation, explain
from sb3_anq.memory import ANQMemory, episode_returns, sorted_positions

SelfANQ = TypeVar("SelfANQ", bound="ANQ")


class ANQ(OffPolicyAlgorithm):
    """
    Approximate Nearest-Neighbor Q Learning (ANQ), a white-box, memory-based algorithm for
    continuous control: "ANQ: Approximate Nearest-Neighbor Q Learning" (NeurIPS 2023 submission).
    There is no actor network; the policy is its memory of past transitions. Algorithm 1: at each
    env step the policy's acting rule (:mod:`sb3_anq.anq.acting`; the paper's: the stored action of
    the nearest row with the highest q, eq. 8-10) acts and the transition is APPENDed; every
    ``train_freq`` steps a learning phase (``train``) runs Algorithm 1's steps, one method each.

    The defaults are the paper's settings (section 4.1); where it is silent, see docs/hyperparameters.md.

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
    :param action_noise: the exploration noise, an SB3 ``ActionNoise`` in scaled action units. None: the
        paper's N(0, 0.1) from ANQ's own noise stream; ``sb3_anq.common.noise``'s Gaussian noises given
        no generator draw from that stream, and ``DecayingGaussianActionNoise`` decays over ``learn()``
    :param q_tolerance: stop the Q iteration when the largest change of a sweep is below this (> 0)
    :param max_q_iterations: at most this many sweeps per learning phase
    :param q_lower_bound: ``"none"`` (paper: eq. 7 alone) or ``"trajectory"``: each sweep takes
        ``q = max(r + gamma v, G)``, G the discounted return along the row's own stored trajectory
        (GEM/MFEC-style; not in the paper)
    :param normalize_observations: standardise the Sim-Encoder's inputs with the memory's mean and
        std at each learning phase (not in the paper: False; redundant with ``VecNormalize``)
    :param store_sim_state: keep the MuJoCo state (qpos, qvel) of s_t in every row to render retrieved states
        (``sb3_anq.explain``). None: in a DummyVecEnv (free), not through SubprocVecEnv; True: both; False: never
    :param replay_buffer_class: the memory class (default :class:`ANQMemory`)
    :param replay_buffer_kwargs: arguments of the memory: its HNSW index's ``hnsw_m`` (paper 16),
        ``ef_search`` (paper "ef" 10) and ``ef_construction`` (not stated; 16)
    :param policy_kwargs: arguments of the policy: the Sim-Encoder's (``net_arch``, ``embedding_dim``,
        ``temperature``, ...) and the acting rule's (``acting_rule``, ``acting_rule_kwargs``)
    :param stats_window_size: episodes averaged in the rollout logs
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param verbose: 0 none, 1 info, 2 debug
    :param seed: random seed (SB3's global seeding, and ANQ's own generators for the noise, the
        encoder's minibatches and the acting rule's draws, which never touch numpy's global state)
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
        action_noise: ActionNoise | None = None,
        q_tolerance: float = 0.01,
        max_q_iterations: int = 1000,
        q_lower_bound: str = "none",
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
        check_policy(policy, self.policy_aliases)
        super().__init__(
            policy, env, learning_rate, buffer_size, learning_starts, batch_size, tau=1.0, gamma=gamma,
            train_freq=train_freq, gradient_steps=gradient_steps, action_noise=action_noise,
            replay_buffer_class=replay_buffer_class or ANQMemory, replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=False, policy_kwargs=policy_kwargs, stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log, verbose=verbose, device=device, seed=seed, sde_support=False,
            supported_action_spaces=(spaces.Box,), support_multi_env=True,
        )
        # n_neighbors is the policy's (its acting rule retrieves that many rows, and the value estimate
        # takes as many): ANQ passes its argument on, as SB3 passes use_sde, and refuses a second value.
        given = self.policy_kwargs.get("n_neighbors")
        if given is not None and given != n_neighbors:
            raise ValueError(f"n_neighbors is given twice, {n_neighbors} to ANQ and {given} in policy_kwargs: "
                             "pass it to ANQ only (ANQ(n_neighbors=...)).")
        self.policy_kwargs = {**self.policy_kwargs, "n_neighbors": n_neighbors}
        self.q_tolerance = q_tolerance
        self.max_q_iterations = max_q_iterations
        self.q_lower_bound = q_lower_bound
        self.normalize_observations = normalize_observations
        self.store_sim_state = store_sim_state
        # Env steps (per env) collected since the last learning phase: learning phases fall on
        # multiples of train_freq however learn() calls are split, so resumed training is exact.
        self._steps_since_learning = 0
        self._n_learning_phases = 0
        self._evaluated_next_key = 0  # rows with a key from here on have not been evaluated yet
        # ANQ's own random streams (the noise of eq. 10, the encoder's minibatches, the acting rule's
        # draws), never numpy's global state: saved with the model, so resumption is exact.
        streams = np.random.SeedSequence(seed).spawn(3)
        self._noise_rng, self._sample_rng, self._rule_rng = (np.random.default_rng(stream) for stream in streams)
        if _init_setup_model:
            self._setup_model()

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        # Checked here, before SB3 wraps the env (e.g. transposes images) and asserts on its spaces:
        # SB3 calls this at construction, in load and in set_env, always before its own checks.
        check_spaces(env.observation_space, env.action_space)
        return OffPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    def _setup_model(self) -> None:
        # ANQ.load(path, n_neighbors=k) sets an attribute (and files written before n_neighbors was the
        # policy's hold one, equal to their policy_kwargs'): it goes to the policy.
        if "n_neighbors" in self.__dict__:
            self.policy_kwargs = {**self.policy_kwargs, "n_neighbors": self.__dict__.pop("n_neighbors")}
        check_hyperparameters(self)
        self.replay_buffer_kwargs = dict(self.replay_buffer_kwargs or {})
        if "sim_state_dim" not in self.replay_buffer_kwargs:  # a loaded model keeps its saved width
            self.replay_buffer_kwargs["sim_state_dim"] = SimStateReader.width(self.env, self.store_sim_state)
        self.policy_kwargs = {**self.policy_kwargs, "n_neighbors": int(self.policy_kwargs["n_neighbors"])}
        super()._setup_model()
        self.action_noise = with_noise_stream(self.action_noise, int(np.prod(self.action_space.shape)), self._noise_rng)  # type: ignore[arg-type]
        self._attach()

    def _attach(self) -> None:
        """Give the policy the memory and the acting rule's random stream."""
        self.policy.attach(self.replay_buffer, self._rule_rng)

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer`` (a pickled memory), then the policy acts from the loaded memory."""
        super().load_replay_buffer(path, truncate_last_traj)
        self._attach()

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """
        SB3's ``set_parameters``: the Sim-Encoder's weights and optimiser only (so ``get_parameters`` too).
        ANQ's policy is its memory and its acting rule's state: copy an agent with ``save``/``load``.
        """
        super().set_parameters(load_path_or_dict, exact_match, device)
        if len(self.replay_buffer) == 0 and self.num_timesteps == 0:
            warnings.warn("set_parameters copied the Sim-Encoder's weights only: ANQ's policy is its memory, and this "
                          "model's memory is empty, so it acts at random. Use ANQ.load(path) for the whole agent, or "
                          "load_replay_buffer.", stacklevel=2)

    @property
    def n_neighbors(self) -> int:
        """Rows retrieved per action choice and per value estimate (paper 10): the policy's."""
        policy = getattr(self, "policy", None)
        return policy.n_neighbors if policy is not None else int(self.policy_kwargs["n_neighbors"])

    def predict(self, observation: np.ndarray | dict[str, np.ndarray], state: tuple[np.ndarray, ...] | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = False
                ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``: the policy's action, and with ``deterministic=False`` one draw of the exploration noise added (eq. 10)."""
        return self.policy.predict(observation, state, episode_start, deterministic, action_noise=self.action_noise)

    @property
    def memory(self) -> ANQMemory:
        """The memory (the paper's key-value database): the same object as ``replay_buffer``."""
        return self.replay_buffer

    @property
    def acting_rule(self) -> ActingRule:
        """The rule the policy acts by (``policy.acting_rule``)."""
        return self.policy.acting_rule

    # ------------------------------------------------------------------ collecting (acting, APPEND)
    def _sample_action(self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
                       ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < learning_starts or not self.replay_buffer.is_indexed:
            scaled = self.policy.random_actions(n_envs)
        else:
            assert self._last_obs is not None, "self._last_obs was not set"
            scaled = self.policy.scaled_action(self._last_obs, action_noise, exploring=True)  # type: ignore[arg-type]  # eq. (8)-(10)
        if self.replay_buffer.sim_state_dim:  # the state of s_t: env.step comes right after this
            reader = getattr(self, "_sim_state_reader", None)
            if reader is None or reader.env is not self.env:
                reader = self._sim_state_reader = SimStateReader(self.env, bool(self.store_sim_state))
            self._last_sim_states = reader.read_or_nan(self.replay_buffer.sim_state_dim)
        return self.policy.unscale_action(scaled), scaled

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: np.ndarray | dict[str, np.ndarray],
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        # The memory keeps the unnormalised observations and rewards (as SB3's buffers do).
        vec_normalize = self._vec_normalize_env
        if vec_normalize is not None:
            new_obs_, reward_ = vec_normalize.get_original_obs(), vec_normalize.get_original_reward()
        else:
            self._last_original_obs, new_obs_, reward_ = self._last_obs, new_obs, reward
        memory: ANQMemory = replay_buffer  # type: ignore[assignment]
        ended = np.flatnonzero(dones) if dones.any() else None
        episodes = None if ended is None else memory.current_episodes()[ended]
        memory.append_step(  # APPEND
            self._last_original_obs, new_obs_, buffer_action, reward_, dones, infos,
            first_timestep=self.num_timesteps - len(dones) + 1, sim_states=getattr(self, "_last_sim_states", None),
            unnormalize=None if vec_normalize is None else vec_normalize.unnormalize_obs,
        )
        self._last_obs = new_obs  # type: ignore[assignment]
        if vec_normalize is not None:
            self._last_original_obs = new_obs_
        if episodes is not None:  # the acting rule learns from whole episodes there (e.g. ARS's returns)
            returns = np.array([memory.episode_return(episode) for episode in episodes.tolist()])
            self.policy.acting_rule.episodes_ended(ended, episodes, returns)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ the learning loop (Algorithm 1)
    def learn(self: SelfANQ, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 4,
              tb_log_name: str = "ANQ", reset_num_timesteps: bool = True, progress_bar: bool = False) -> SelfANQ:
        total_timesteps, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        callback.on_training_start(locals(), globals())
        assert self.env is not None and isinstance(self.train_freq, TrainFreq)
        per_step = self.train_freq.unit == TrainFrequencyUnit.STEP
        if per_step and not self.replay_buffer.is_indexed:
            warn_if_no_phase_can_run(self, total_timesteps)
        while self.num_timesteps < total_timesteps:
            train_freq = self.train_freq
            if per_step:
                # Stop at the next learning phase or at the end of the budget, whichever comes first.
                remaining = -(-(total_timesteps - self.num_timesteps) // self.env.num_envs)
                until_phase = self.train_freq.frequency - self._steps_since_learning
                train_freq = TrainFreq(max(1, min(remaining, until_phase)), TrainFrequencyUnit.STEP)
            rollout = self.collect_rollouts(self.env, callback, train_freq, self.replay_buffer, self.action_noise,
                                            self.learning_starts, log_interval)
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

    def train(self, gradient_steps: int, batch_size: int = 512) -> None:
        """One learning phase of Algorithm 1 over the whole memory, its steps in order (each a method)."""
        memory = self.replay_buffer
        timings: dict[str, float] = {}
        memory.trim()
        keys = memory.live_keys()
        rows = memory.get(keys, fields=("observation", "next_observation", "reward", "terminated", "q", "episode_id", "episode_step"))
        inputs = self._encoder_inputs(rows["observation"])
        if self.normalize_observations:
            self.policy.encoder.set_input_statistics(inputs.mean(axis=0), inputs.std(axis=0))
        with _timed(timings, "encoder_update"):
            losses = self._update_encoder(keys, gradient_steps, batch_size)  # 1.
        with _timed(timings, "encode"):
            next_embeddings, successors, next_rows = self._embed(keys, rows, inputs)  # 2.
        with _timed(timings, "index"):
            memory.index()
        with _timed(timings, "search"):
            neighbor_rows = self._search_successors(keys, rows, next_embeddings, next_rows)  # 3.
        with _timed(timings, "q_iteration"):
            result = self._evaluate_policy(keys, rows, neighbor_rows, successors)  # 4.
        refreshed = self.policy.acting_rule.refresh(keys, rows, inputs)  # 5. after policy evaluation
        noise_std = step_noise_schedule(self.action_noise, self._current_progress_remaining)  # a decaying one
        self._n_updates += gradient_steps
        self._n_learning_phases += 1
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if losses:
            self.logger.record("train/contrastive_loss", float(np.mean(losses)))
        for name, value in (("learning_phases", self._n_learning_phases), ("q_iterations", result.n_iterations),
                            ("q_max_change", result.max_change), ("q_converged", int(result.converged)),
                            ("memory_size", len(memory)), ("mean_q", float(np.mean(result.q_values))), *refreshed.items()):
            self.logger.record(f"train/{name}", value)
        if noise_std is not None:
            self.logger.record("train/noise_std", noise_std)
        for name, seconds in timings.items():
            self.logger.record(f"time/learn_{name}_s", seconds)
        release_free_heap()

    def _update_encoder(self, keys: np.ndarray, gradient_steps: int, batch_size: int) -> list[float]:
        """1. The Sim-Encoder: eq. (4), contrastive learning with s_t+1 as the positive of s_t. Returns the losses."""
        memory, policy = self.replay_buffer, self.policy
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            batch = memory.get(memory.sample_keys(batch_size, self._sample_rng, among=keys), fields=("observation", "next_observation"))
            obs = th.as_tensor(self._encoder_inputs(batch["observation"]), device=self.device)
            next_obs = th.as_tensor(self._encoder_inputs(batch["next_observation"]), device=self.device)
            loss = contrastive_loss(policy.encoder(obs), policy.encoder(next_obs), policy.temperature)
            policy.optimizer.zero_grad()
            loss.backward()
            policy.optimizer.step()
            losses.append(loss.item())
        policy.set_training_mode(False)
        return losses

    def _embed(self, keys: np.ndarray, rows: dict[str, np.ndarray], inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """2. Re-embed every row: e_t for SEARCH (INDEX follows), e_t+1 for the value of s_t+1 (returned,
        with each row's successor position and the position whose s_t is the row's s_t+1, or -1)."""
        memory, policy = self.replay_buffer, self.policy
        embeddings = policy.embed(inputs)
        # s_t+1 of a row is mostly s_t of the next row of its episode: reuse that embedding.
        successors = memory.successor_positions(keys)
        next_rows = memory.next_state_positions(keys, successors)
        reuse = next_rows >= 0
        next_embeddings = np.empty_like(embeddings)
        next_embeddings[reuse] = embeddings[next_rows[reuse]]
        next_embeddings[~reuse] = policy.embed(self._encoder_inputs(rows["next_observation"][~reuse]))
        memory.set_embeddings(keys, embeddings)
        return next_embeddings, successors, next_rows

    def _search_successors(self, keys: np.ndarray, rows: dict[str, np.ndarray], next_embeddings: np.ndarray,
                           next_rows: np.ndarray) -> np.ndarray:
        """3. SEARCH the ``n_neighbors`` of every s_t+1, once per phase: their positions in ``keys`` (-1: none).
        A terminal s_t+1 has no value (eq. 7 does not bootstrap there): no search. Where s_t+1 is the next
        row's s_t, the search starts from that row's node in the graph (about 40% less time, same recall)."""
        bootstraps = ~rows["terminated"]
        neighbor_keys = np.full((len(keys), self.n_neighbors), -1, dtype=np.int64)
        if bootstraps.any():
            entry_keys = np.where(next_rows >= 0, keys[np.maximum(next_rows, 0)], -1)
            neighbor_keys[bootstraps] = self.replay_buffer.search(
                next_embeddings[bootstraps], self.n_neighbors, normalized=True, entry_keys=entry_keys[bootstraps]
            )[0]
        return np.where(neighbor_keys >= 0, sorted_positions(keys, neighbor_keys), -1)

    def _evaluate_policy(self, keys: np.ndarray, rows: dict[str, np.ndarray], neighbor_rows: np.ndarray,
                         successors: np.ndarray) -> QIterationResult:
        """4. Policy evaluation in memory, eq. (6)-(7), iterated to convergence; then UPDATE the q column."""
        q_init = rows["q"].copy()
        new_rows = keys >= self._evaluated_next_key  # not yet in any policy evaluation
        if new_rows.any():
            returns = episode_returns(rows["episode_id"], rows["episode_step"], rows["reward"], rows["terminated"], self.gamma)
            q_init[new_rows] = returns[new_rows]
        result = iterate_q(rows["reward"], rows["terminated"], neighbor_rows, q_init, self.gamma, self.q_tolerance,
                           self.max_q_iterations, successors=successors if self.q_lower_bound == "trajectory" else None)
        self.replay_buffer.update(keys, result.q_values)
        self._evaluated_next_key = self.replay_buffer.next_key
        return result

    # ------------------------------------------------------------------ explaining
    def explain(self, observation: np.ndarray) -> Explanation | list[Explanation]:
        """
        Why does the deterministic policy take its action in ``observation``? An :class:`~sb3_anq.explain.Explanation`
        (a list for a batch): the action, exactly ``predict(observation, deterministic=True)``, the rows it came
        from and how they combine.
        """
        return explain(self.policy, observation)

    def forget(self, keys: Any) -> np.ndarray:
        """
        Remove evidence from the policy: drop the memory rows ``keys`` (or those a boolean mask over
        ``memory.live_keys()`` marks) from the memory and the acting rule, so the next choice no longer
        sees them; their q values' influence on other rows goes at the next learning phase. Returns them.
        """
        return self.policy.forget(keys)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_sim_state_reader", "_last_sim_states"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, exclude: Any = None, include: Any = None,
             store_embeddings: bool = False) -> None:
        """
        Save the model, its memory and its acting rule's state in one zip file (docs/file-format.md),
        atomically: a crash or a kill during save leaves any previous file intact (a killed save's
        ``.<name>.tmp-<pid>`` file is removed by the next load or save of the same path). A failed write (a full
        disk) is an ``OSError`` naming the path.

        :param store_embeddings: keep the memory's embeddings in the file (about 100 MB more at 500k rows)
            instead of computing them again at load, which gives them bit for bit only on the same kind of
            device and torch build: for a model to be loaded on another device (CPU, GPU)
        """
        buffer = io.BytesIO()
        # What the acting rule learnt (e.g. the elite) is no tensor, so not in the policy's state dict:
        # it goes with the attributes SB3 pickles, for this write only.
        self._acting_rule_state = self.policy.acting_rule.state_dict()
        try:
            super().save(buffer, exclude=exclude, include=include)
        finally:
            del self._acting_rule_state
        embed = None if store_embeddings else self.policy.embed
        save_util.write_atomically(path, save_util.add_anq_members(buffer, self.replay_buffer, self.action_space, embed))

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
        Load a model saved by :meth:`save`, memory included. A file that cannot be loaded (truncated,
        damaged, not an ANQ file, of another format version, or given with an env whose spaces differ)
        raises one ``ValueError`` naming the file and the member at fault. The checksums catch
        accidents, not tampering, and SB3's members are pickled: load only files from a trusted source.

        Resuming (same env object, ``force_reset=False``, then ``learn(m, reset_num_timesteps=False)``)
        continues bit for bit on the CPU: docs/design.md, "Saving and resuming", says what is in the file.
        """
        raw = save_util.read_model_file(path)
        memory_bytes, state = save_util.read_anq_members(raw, path)
        try:
            # SB3 builds a fresh policy (torch draws its initial weights) before loading the saved ones:
            # fork_rng puts the user's torch RNG state back afterwards. Its set_parameters runs before the
            # memory below is restored: set_parameters' warning of an empty memory does not apply.
            with th.random.fork_rng(devices=[]), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="set_parameters copied the Sim-Encoder's weights only")
                model = super().load(io.BytesIO(raw), env=env, device=device, custom_objects=custom_objects,
                                     print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        except Exception as error:  # e.g. an env whose spaces differ; the members were checked before
            raise ValueError(f"cannot load {path}: {error}") from error
        check_optimizer_state(model.policy, path)
        save_util.load_memory(model.replay_buffer, memory_bytes, model.policy.embed, path)
        rule_state = model.__dict__.pop("_acting_rule_state", None)
        if rule_state:
            model.policy.acting_rule.load_state_dict(rule_state)
        save_util.set_rng_state(state, model.action_space)
        return model


@contextlib.contextmanager
def _timed(timings: dict[str, float], name: str) -> Iterator[None]:
    tic = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - tic

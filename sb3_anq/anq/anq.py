"""ANQ: Approximate Nearest-Neighbor Q Learning, as an SB3 off-policy algorithm."""

from __future__ import annotations

import io
import pathlib
import time
import warnings
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise, VectorizedActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecEnv

from sb3_anq.anq.policies import ANQPolicy, EliteEpisodes, GaussianActionNoise, check_spaces, contrastive_loss
from sb3_anq.common import save_util
from sb3_anq.common.q_iteration import LOWER_BOUNDS, iterate_q
from sb3_anq.common.sim_state import SimStateReader
from sb3_anq.common.utils import release_free_heap
from sb3_anq.memory import ANQMemory, episode_returns, sorted_positions

SelfANQ = TypeVar("SelfANQ", bound="ANQ")

#: With an elite, the share of exploring episodes that follow it (the rest take the paper's choice,
#: which keeps other behaviour coming into the memory): issue 17's probe value, not tuned.
ELITE_FRACTION = 0.8

class ANQ(OffPolicyAlgorithm):
    """
    Approximate Nearest-Neighbor Q Learning (ANQ), a white-box, memory-based algorithm for
    continuous control: "ANQ: Approximate Nearest-Neighbor Q Learning" (NeurIPS 2023 submission).
    There is no actor network; the policy is its memory of past transitions. Algorithm 1:

    - acting (``collect_rollouts``): embed s_t with the Sim-Encoder, SEARCH the ``n_neighbors``
      nearest stored rows, take the stored action of the one with the highest q, add Gaussian
      noise (eq. 8-10), APPEND the transition; with ``elite_episodes`` (not in the paper) the
      action comes from the best stored episodes instead (``ANQPolicy.choose``);
    - every ``train_freq`` steps, a learning phase (``train``): 1. update the Sim-Encoder by
      contrastive learning on (s_t, s_t+1) pairs (eq. 4); 2. re-embed every row and INDEX;
      3. SEARCH the neighbours of every row's s_t+1 once; 4. iterate ``q = r + gamma *
      mean(q[neighbours])`` over all rows until the largest change is below ``q_tolerance``
      (eq. 6-7), then UPDATE the q column; 5. with ``elite_episodes``, choose the elite.

    New rows start their first policy evaluation from the discounted return of their episode: any
    start converges to the same fixed point (a gamma-contraction), a close one in fewer sweeps.

    The defaults are the paper's settings (section 4.1) where it gives them: learning rate 3e-4,
    batch 512, Adam, memory of 500,000 rows, HNSW M=16 and ef=10, learning every 40,000 env steps,
    10 neighbours. Where it is silent the choice is documented below and in docs/hyperparameters.md.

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
    :param noise_mean: mean mu of the Gaussian exploration noise, in scaled action units ([-1, 1])
    :param noise_std: its standard deviation sigma, scaled units (paper: not stated; 0.1)
    :param noise_std_final: None (paper: constant noise) or the ``noise_std`` reached at the end of
        the ``learn()`` budget, decayed linearly at each learning phase (not in the paper)
    :param action_noise: an SB3 ``ActionNoise`` to use instead of the Gaussian one
    :param q_tolerance: stop the Q iteration when the largest change of a sweep is below this (> 0)
    :param max_q_iterations: at most this many sweeps per learning phase
    :param q_lower_bound: ``"none"`` (paper: eq. 7 alone) or ``"trajectory"``: each sweep takes
        ``q = max(r + gamma v, G)``, G the discounted return along the row's own stored trajectory
        (GEM/MFEC-style; not in the paper)
    :param elite_episodes: 0 (paper) or how many of the best finished episodes stored the policy
        replays: the deterministic policy acts from the elite rows nearest to the state (standardised
        observation distance), and so do 80% of the exploring episodes (``ELITE_FRACTION``; the
        others take the paper's choice); not in the paper (docs/research/learning-redesign.md)
    :param elite_neighbors: 1: act with the nearest elite row's action; k > 1: with a locally
        weighted linear regression of the action over the k nearest elite rows (a feedback
        controller; its weights on the stored actions are exact)
    :param hnsw_m: HNSW graph degree (paper 16)
    :param ef_search: HNSW efSearch (paper "ef" 10)
    :param ef_construction: HNSW efConstruction (paper: not stated; FAISS's default is 40). 16
        builds the index about twice as fast at the same recall on the learned embeddings
    :param normalize_observations: standardise the Sim-Encoder's inputs with the memory's mean and
        std at each learning phase (not in the paper: False; redundant with ``VecNormalize``)
    :param store_sim_state: keep the MuJoCo state (qpos, qvel) of s_t in every row, so that retrieved
        states can be rendered (``sb3_anq.explain``). None: for MuJoCo envs in a DummyVecEnv (free)
        but not through SubprocVecEnv (a pipe round trip per step); True: both; False: never
    :param replay_buffer_class: the memory class (default :class:`ANQMemory`)
    :param replay_buffer_kwargs: extra arguments of the memory
    :param policy_kwargs: arguments of the policy (``net_arch``, ``embedding_dim``, ``temperature``, ...)
    :param stats_window_size: episodes averaged in the rollout logs
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param verbose: 0 none, 1 info, 2 debug
    :param seed: random seed (SB3's global seeding, and ANQ's own generators for the noise and the
        encoder's minibatches, which never touch numpy's global state)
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
        noise_std_final: float | None = None,
        action_noise: ActionNoise | None = None,
        q_tolerance: float = 0.01,
        max_q_iterations: int = 1000,
        q_lower_bound: str = "none",
        elite_episodes: int = 0,
        elite_neighbors: int = 1,
        hnsw_m: int = 16,
        ef_search: int = 10,
        ef_construction: int = 16,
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
            policy, env, learning_rate, buffer_size, learning_starts, batch_size, tau=1.0, gamma=gamma,
            train_freq=train_freq, gradient_steps=gradient_steps, action_noise=action_noise,
            replay_buffer_class=replay_buffer_class or ANQMemory, replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=False, policy_kwargs=policy_kwargs, stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log, verbose=verbose, device=device, seed=seed, sde_support=False,
            supported_action_spaces=(spaces.Box,), support_multi_env=True,
        )
        self.n_neighbors = n_neighbors
        self.noise_mean = noise_mean
        self.noise_std = noise_std
        self.noise_std_final = noise_std_final
        self._own_noise = action_noise is None  # ANQ builds its NormalActionNoise(noise_mean, noise_std)
        self.q_tolerance = q_tolerance
        self.max_q_iterations = max_q_iterations
        self.q_lower_bound = q_lower_bound
        self.elite_episodes = elite_episodes
        self.elite_neighbors = elite_neighbors
        self.elite: EliteEpisodes | None = None
        self._following_elite = np.zeros(0, dtype=bool)  # per env: does its current episode follow the elite?
        self.hnsw_m = hnsw_m
        self.ef_search = ef_search
        self.ef_construction = ef_construction
        self.normalize_observations = normalize_observations
        self.store_sim_state = store_sim_state
        # Env steps (per env) collected since the last learning phase: learning phases fall on
        # multiples of train_freq however learn() calls are split, so resumed training is exact.
        self._steps_since_learning = 0
        self._n_learning_phases = 0
        self._evaluated_next_key = 0  # rows with a key from here on have not been evaluated yet
        # ANQ's own random streams (the noise of eq. 10, the encoder's minibatches), never numpy's
        # global state: saved with the model, so resumption is exact without touching the user's RNG.
        noise_seed, sample_seed, elite_seed = np.random.SeedSequence(seed).spawn(3)
        self._noise_rng, self._sample_rng = np.random.default_rng(noise_seed), np.random.default_rng(sample_seed)
        self._elite_rng = np.random.default_rng(elite_seed)
        if _init_setup_model:
            self._setup_model()

    def _check_hyperparameters(self) -> None:
        freq = self.train_freq.frequency if isinstance(self.train_freq, TrainFreq) else self.train_freq
        freq = freq[0] if isinstance(freq, tuple) else freq
        checks = [
            (int(self.n_neighbors) >= 1, f"n_neighbors must be at least 1, got {self.n_neighbors}."),
            (int(self.batch_size) >= 1, f"batch_size must be at least 1, got {self.batch_size}."),
            (int(self.buffer_size) >= int(self.batch_size), f"buffer_size ({self.buffer_size}) must be at least batch_size ({self.batch_size})."),
            (int(self.n_neighbors) <= int(self.buffer_size),
             f"n_neighbors ({self.n_neighbors}) cannot exceed the memory size buffer_size ({self.buffer_size})."),
            (0.0 <= float(self.gamma) < 1.0, f"gamma must lie in [0, 1), got {self.gamma}."),
            (float(self.noise_std) >= 0.0, f"noise_std (sigma of the exploration noise) must be >= 0, got {self.noise_std}."),
            (self.noise_std_final is None or float(self.noise_std_final) >= 0.0,
             f"noise_std_final must be None (constant noise) or >= 0, got {self.noise_std_final}."),
            (self.noise_std_final is None or self._own_noise,
             "noise_std_final decays ANQ's own Gaussian noise (noise_std); it cannot schedule a user's "
             f"action_noise ({type(self.action_noise).__name__}). Pass one or the other."),
            (float(self.q_tolerance) > 0.0, f"q_tolerance must be > 0, got {self.q_tolerance}."),
            (int(self.max_q_iterations) >= 1, f"max_q_iterations must be at least 1, got {self.max_q_iterations}."),
            (int(self.gradient_steps) >= 0, f"gradient_steps must be >= 0, got {self.gradient_steps}."),
            (self.q_lower_bound in LOWER_BOUNDS, f"q_lower_bound must be one of {LOWER_BOUNDS}, got {self.q_lower_bound!r}."),
            (int(self.elite_episodes) >= 0, f"elite_episodes must be >= 0 (0: no elite), got {self.elite_episodes}."),
            (int(self.elite_neighbors) >= 1, f"elite_neighbors must be at least 1, got {self.elite_neighbors}."),
            (int(self.learning_starts) >= 0, f"learning_starts must be >= 0, got {self.learning_starts}."),
            (int(freq) >= 1, f"train_freq must be at least 1, got {freq}."),
        ] + [(int(getattr(self, name)) >= 1, f"{name} must be at least 1, got {getattr(self, name)}.")
             for name in ("hnsw_m", "ef_search", "ef_construction")]
        for passed, message in checks:
            if not passed:
                raise ValueError(message)

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        # Checked here, before SB3 wraps the env (e.g. transposes images) and asserts on its spaces:
        # SB3 calls this at construction, in load and in set_env, always before its own checks.
        check_spaces(env.observation_space, env.action_space)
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
            self.replay_buffer_kwargs["sim_state_dim"] = SimStateReader.width(self.env, self.store_sim_state)
        super()._setup_model()
        if self.action_noise is None and (self.noise_std > 0 or self.noise_std_final is not None):
            action_dim = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
            self.action_noise = GaussianActionNoise(
                np.full(action_dim, self.noise_mean, dtype=np.float32), np.full(action_dim, self.noise_std, dtype=np.float32),
                self._noise_rng,
            )
        self._attach_memory()

    def _attach_memory(self) -> None:
        self.policy.memory = self.replay_buffer
        self.policy.n_neighbors = int(self.n_neighbors)
        self.policy.action_noise = self.action_noise
        self.policy.elite = self.elite
        self.policy.elite_neighbors = int(self.elite_neighbors)

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer`` (a pickled memory), then the policy searches the loaded memory."""
        super().load_replay_buffer(path, truncate_last_traj)
        self._attach_memory()

    @property
    def memory(self) -> ANQMemory:
        """The key-value memory (the same object as ``replay_buffer``)."""
        return self.replay_buffer

    # ------------------------------------------------------------------ collecting (acting, APPEND)
    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < learning_starts or not self.replay_buffer.is_indexed:
            scaled = self.policy.random_actions(n_envs)
        else:
            assert self._last_obs is not None, "self._last_obs was not set"
            scaled = self.policy.scaled_action(self._last_obs, action_noise, self._elite_followers(n_envs))  # type: ignore[arg-type]  # eq. (8)-(10)
        if self.replay_buffer.sim_state_dim:  # the state of s_t: env.step comes right after this
            reader = getattr(self, "_sim_state_reader", None)
            if reader is None or reader.env is not self.env:
                reader = self._sim_state_reader = SimStateReader(self.env, bool(self.store_sim_state))
            self._last_sim_states = reader.read_or_nan(self.replay_buffer.sim_state_dim)
        return self.policy.unscale_action(scaled), scaled

    def _elite_followers(self, n_envs: int) -> np.ndarray | None:
        """Which envs' current episodes follow the elite, drawn at each episode's first step."""
        if self.elite is None:
            return None
        if len(self._following_elite) != n_envs:
            self._following_elite = np.zeros(n_envs, dtype=bool)
        starts = self.replay_buffer.steps_into_episode() == 0
        if starts.any():
            self._following_elite[starts] = self._elite_rng.random(int(starts.sum())) < ELITE_FRACTION
        return self._following_elite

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
        vec_normalize = self._vec_normalize_env
        if vec_normalize is not None:
            new_obs_, reward_ = vec_normalize.get_original_obs(), vec_normalize.get_original_reward()
        else:
            self._last_original_obs, new_obs_, reward_ = self._last_obs, new_obs, reward
        replay_buffer.append_step(  # type: ignore[attr-defined]  # APPEND
            self._last_original_obs, new_obs_, buffer_action, reward_, dones, infos,
            first_timestep=self.num_timesteps - len(dones) + 1, sim_states=getattr(self, "_last_sim_states", None),
            unnormalize=None if vec_normalize is None else vec_normalize.unnormalize_obs,
        )
        self._last_obs = new_obs  # type: ignore[assignment]
        if vec_normalize is not None:
            self._last_original_obs = new_obs_

    # ------------------------------------------------------------------ the learning loop (Algorithm 1)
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
        if per_step and not self.replay_buffer.is_indexed:
            self._warn_if_no_phase_can_run(total_timesteps)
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

    def _warn_if_no_phase_can_run(self, total_timesteps: int) -> None:
        """A budget that ends before the first learning phase leaves a policy that acts at random: say so."""
        n_envs = self.env.num_envs  # type: ignore[union-attr]
        per_env = -(-(total_timesteps - self.num_timesteps) // n_envs)
        until_phase = self.train_freq.frequency - self._steps_since_learning  # type: ignore[union-attr]
        first = max(until_phase, (self.learning_starts - self.num_timesteps) // n_envs + 1)
        if per_env < first:
            warnings.warn(
                f"learn() will run no learning phase: the budget ends at {total_timesteps} env steps, but the first "
                f"phase comes after {self.num_timesteps + first * n_envs} (train_freq={self.train_freq.frequency} "  # type: ignore[union-attr]
                f"steps per env, learning_starts={self.learning_starts}). Until a phase has run every action is "
                "uniformly random, also with deterministic=True. Raise the budget or lower train_freq.",
                stacklevel=3,
            )

    def _encoder_inputs(self, observations: np.ndarray) -> np.ndarray:
        """Stored (unnormalised) observations as the policy sees them: through VecNormalize if used."""
        if self._vec_normalize_env is not None:
            return self._vec_normalize_env.normalize_obs(observations)  # type: ignore[return-value]
        return observations

    def train(self, gradient_steps: int, batch_size: int = 512) -> None:
        """One learning phase of Algorithm 1 over the whole memory."""
        memory, policy = self.replay_buffer, self.policy
        timings: dict[str, float] = {}
        memory.trim()
        keys = memory.live_keys()
        rows = memory.get(keys, fields=("observation", "next_observation", "reward", "terminated", "q", "episode_id", "episode_step"))
        if self.normalize_observations:
            inputs = self._encoder_inputs(rows["observation"])
            policy.encoder.set_input_statistics(inputs.mean(axis=0), inputs.std(axis=0))

        # 1. Sim-Encoder: eq. (4), contrastive learning with s_t+1 as the positive of s_t.
        tic = time.perf_counter()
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
        timings["encoder_update"] = time.perf_counter() - tic

        # 2. Re-embed every row (e_t for SEARCH, e_t+1 for the value of s_t+1), then INDEX.
        tic = time.perf_counter()
        embeddings = policy.embed(self._encoder_inputs(rows["observation"]))
        # s_t+1 of a row is mostly s_t of the next row of its episode: reuse that embedding.
        successors = memory.successor_positions(keys)
        next_rows = memory.next_state_positions(keys, successors)
        reuse = next_rows >= 0
        next_embeddings = np.empty_like(embeddings)
        next_embeddings[reuse] = embeddings[next_rows[reuse]]
        next_embeddings[~reuse] = policy.embed(self._encoder_inputs(rows["next_observation"][~reuse]))
        memory.set_embeddings(keys, embeddings)
        timings["encode"] = time.perf_counter() - tic
        tic = time.perf_counter()
        memory.index()
        timings["index"] = time.perf_counter() - tic

        # 3. SEARCH the neighbours of every s_t+1, once per phase. A terminal s_t+1 has no value
        # (eq. 7 does not bootstrap there): no search. Where s_t+1 is the next row's s_t, the search
        # starts from that row's own node in the graph (about 40% less search time, same recall).
        tic = time.perf_counter()
        bootstraps = ~rows["terminated"]
        neighbor_keys = np.full((len(keys), self.n_neighbors), -1, dtype=np.int64)
        if bootstraps.any():
            entry_keys = np.where(reuse, keys[np.maximum(next_rows, 0)], -1)
            neighbor_keys[bootstraps] = memory.search(
                next_embeddings[bootstraps], self.n_neighbors, normalized=True, entry_keys=entry_keys[bootstraps]
            )[0]
        neighbor_rows = np.where(neighbor_keys >= 0, sorted_positions(keys, neighbor_keys), -1)
        timings["search"] = time.perf_counter() - tic

        # 4. Policy evaluation in memory, eq. (6)-(7), iterated to convergence; then UPDATE.
        tic = time.perf_counter()
        q_init = rows["q"].copy()
        new_rows = keys >= self._evaluated_next_key  # not yet in any policy evaluation
        if new_rows.any():
            returns = episode_returns(rows["episode_id"], rows["episode_step"], rows["reward"], rows["terminated"], self.gamma)
            q_init[new_rows] = returns[new_rows]
        result = iterate_q(rows["reward"], rows["terminated"], neighbor_rows, q_init, self.gamma, self.q_tolerance,
                           self.max_q_iterations, successors=successors if self.q_lower_bound == "trajectory" else None)
        memory.update(keys, result.q_values)
        self._evaluated_next_key = memory.next_key
        timings["q_iteration"] = time.perf_counter() - tic

        # 5. The elite (not in the paper): the best finished episodes, which the policy replays.
        if self.elite_episodes:
            self._choose_elite(keys, rows)

        if self.noise_std_final is not None:
            self._decay_noise()
        self._n_updates += gradient_steps
        self._n_learning_phases += 1
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if losses:
            self.logger.record("train/contrastive_loss", float(np.mean(losses)))
        for name, value in (("learning_phases", self._n_learning_phases), ("q_iterations", result.n_iterations),
                            ("q_max_change", result.max_change), ("q_converged", int(result.converged)),
                            ("memory_size", len(memory)), ("mean_q", float(np.mean(result.q_values)))):
            self.logger.record(f"train/{name}", value)
        for name, seconds in timings.items():
            self.logger.record(f"time/learn_{name}_s", seconds)
        release_free_heap()

    def _choose_elite(self, keys: np.ndarray, rows: dict[str, np.ndarray]) -> None:
        positions, returns = self.replay_buffer.best_episodes(keys, self.elite_episodes)
        if not len(positions):
            return
        inputs = self._encoder_inputs(rows["observation"])
        self.elite = EliteEpisodes(keys[positions], inputs[positions], self.replay_buffer.action_of(keys[positions]), returns,
                                   rows["episode_id"][positions], inputs.mean(axis=0), inputs.std(axis=0))
        self.policy.elite = self.elite
        self.logger.record("train/elite_rows", len(self.elite))
        self.logger.record("train/elite_return_min", float(returns.min()))
        self.logger.record("train/elite_return_max", float(returns.max()))

    def _decay_noise(self) -> None:
        """``noise_std_final``: sigma falls linearly over the learn() budget, stepped at each learning phase."""
        sigma = self.noise_std_final + (self.noise_std - self.noise_std_final) * self._current_progress_remaining  # type: ignore[operator]
        noises = self.action_noise.noises if isinstance(self.action_noise, VectorizedActionNoise) else [self.action_noise]
        for noise in noises:
            if isinstance(noise, NormalActionNoise):
                noise._sigma[:] = sigma
        self.logger.record("train/noise_std", float(sigma))

    # ------------------------------------------------------------------ explaining
    def explain(self, observation: np.ndarray) -> Any:
        """
        Why does the deterministic policy take its action in ``observation``? An
        :class:`~sb3_anq.explain.Explanation` (a list for a batch): the action, exactly
        ``predict(observation, deterministic=True)``, and the retrieved rows it came from, best first.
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
        dropped = self.policy.forget(keys)
        self.elite = self.policy.elite
        return dropped

    # ------------------------------------------------------------------ saving and loading
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_sim_state_reader", "_last_sim_states"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def save(
        self, path: str | pathlib.Path | io.BufferedIOBase, exclude: Any = None, include: Any = None, store_embeddings: bool = False
    ) -> None:
        """
        Save the model and its memory in one zip file, each value once (file format 2,
        ``sb3_anq.common.save_util``, docs/file-format.md). The write is atomic: a crash or a kill during
        save leaves any previous file intact (a killed save may leave a ``.<name>.tmp-<pid>`` file beside it).

        :param store_embeddings: keep the memory's embeddings in the file (about 100 MB more at 500k rows) instead
            of computing them again at load, where the Sim-Encoder gives them bit for bit only on the
            same kind of device and torch build: for a model to be loaded on another device (CPU, GPU)
        """
        buffer = io.BytesIO()
        super().save(buffer, exclude=exclude, include=include)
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
        Load a model saved by :meth:`save`, memory included. A file that is truncated, damaged (every
        zip member's CRC-32 and the memory's SHA-256 are checked), not an ANQ file, of another format
        version, or given with an env whose spaces differ raises a ``ValueError`` naming the file.

        Resuming (same env object, ``force_reset=False``, then ``learn(m, reset_num_timesteps=False)``)
        continues bit for bit on the CPU: docs/design.md, "Saving and resuming", says what is in the file.
        """
        raw = save_util.read_model_file(path)
        memory_bytes, state = save_util.read_anq_members(raw, path)
        try:
            # SB3 builds a fresh policy (torch draws its initial weights) before loading the saved ones:
            # fork_rng puts the user's torch RNG state back afterwards.
            with th.random.fork_rng(devices=[]):
                model = super().load(io.BytesIO(raw), env=env, device=device, custom_objects=custom_objects,
                                     print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        except (KeyError, ValueError, RuntimeError) as error:  # e.g. an env whose spaces differ
            raise ValueError(f"cannot load {path}: {error}") from error
        save_util.refuse_removed_settings(model.__dict__, path)
        try:
            save_util.memory_from_bytes(model.replay_buffer, memory_bytes, model.policy.embed)
        except (KeyError, ValueError, OSError) as error:
            raise ValueError(f"cannot load {path}: its memory does not fit this model: {error}") from error
        model._attach_memory()
        save_util.set_rng_state(state, model.action_space)
        return model

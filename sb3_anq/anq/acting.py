"""
ANQ's acting rules: how the policy forms an action from the memory's rows, and the evidence it used.

The policy holds one :class:`ActingRule`. :class:`BestQ` is the paper's (eq. 8-9: the stored action
of the neighbour with the highest q); :class:`EliteRule` (not in the paper) acts from the best stored
episodes, and takes the paper's rule in the exploring episodes that do not follow them;
:class:`EliteARS` adds to the elite's regression a linear correction of the state that Augmented Random
Search improves from the exploring episodes' returns. Each
decision carries its evidence (:class:`Decision`), so an explanation is built from the very call
that acts. A new rule subclasses :class:`ActingRule` and is passed as
``policy_kwargs=dict(acting_rule=MyRule, acting_rule_kwargs=...)``.
"""

from __future__ import annotations

import functools
import importlib
import warnings
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import numpy as np
from gymnasium import spaces

from sb3_anq.memory import KeyValueMemory

Embed = Callable[[np.ndarray], np.ndarray]


class Decision(NamedTuple):
    """
    What a rule decided for ``n`` observations from ``k`` rows each, and how the action was formed:
    ``weights is None``: each action is the stored action of the row ``chosen``; otherwise it is
    ``clip(weighted_sum, -1, 1)`` with ``weighted_sum = sum_j weights[:, j] * stored_action(keys[:, j])``,
    or ``clip(weighted_sum + correction, -1, 1)`` where the rule adds a correction.
    """

    actions: np.ndarray  #: (n, action_dim), scaled to [-1, 1]
    chosen: np.ndarray  #: (n,) key of the row whose action was taken (or of largest weight); -1: random
    keys: np.ndarray  #: (n, k) the rows used as evidence, nearest first (-1: none)
    #: (n, k) cosine similarity of the embeddings; the elite: minus the standardised observation distance
    similarities: np.ndarray
    rule: str  #: "q" (eq. 9), "elite" (the nearest elite row) or "elite regression"
    weights: np.ndarray | None = None  #: (n, k) each row's weight in the action
    weighted_sum: np.ndarray | None = None  #: (n, action_dim) the sum before the clip (scaled units)
    #: (n, action_dim) a term added to ``weighted_sum`` before the clip (:class:`EliteARS`: ``M z``)
    correction: np.ndarray | None = None


class ActingRule:
    """
    How the policy acts from its memory. ``act`` is the deterministic policy; ``explore`` the
    exploring policy's action before the noise (one row per env, called once per env step by
    ``learn``); ``refresh`` is Algorithm 1's last step (after policy evaluation); ``forget`` drops rows.

    :param action_space: the env's action space (uniform actions before any index exists)
    :param embed: the Sim-Encoder's embedding of a batch of observations (``ANQPolicy.embed``)
    :param n_neighbors: rows retrieved per choice (paper: 10)
    """

    name: ClassVar[str] = ""

    def __init__(self, action_space: spaces.Box, embed: Embed, n_neighbors: int = 10):
        if int(n_neighbors) < 1:
            raise ValueError(f"n_neighbors must be at least 1, got {n_neighbors}.")
        self.action_space, self.embed, self.n_neighbors = action_space, embed, int(n_neighbors)
        self.memory: KeyValueMemory | None = None
        self.rng: np.random.Generator | None = None

    def attach(self, memory: KeyValueMemory, rng: np.random.Generator | None = None) -> None:
        """The memory to act from and the algorithm's random stream for the rule's own draws."""
        self.memory, self.rng = memory, rng

    def act(self, observations: np.ndarray) -> Decision:
        raise NotImplementedError

    def explore(self, observations: np.ndarray) -> np.ndarray:
        return self.act(observations).actions

    def without_noise(self) -> np.ndarray | None:
        """
        After ``explore``: which of its envs act without the exploration noise (a bool per env), or
        None where every env takes the noise. The noise is drawn for every env all the same, so the
        noise stream does not depend on this answer.
        """
        return None

    def refresh(self, keys: np.ndarray, rows: dict[str, np.ndarray], observations: np.ndarray) -> dict[str, float]:
        """
        After policy evaluation: update the rule from the memory's live rows ``keys`` (``rows``: their
        columns, ``observations`` as the policy sees them). Returns values to log under ``train/``.
        """
        return {}

    def forget(self, keys: np.ndarray) -> None:
        """The rows ``keys`` were dropped from the memory."""

    def state_dict(self) -> dict[str, Any]:
        """What the rule learnt (saved with the model)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


def uniform_actions(action_space: spaces.Box, n: int) -> np.ndarray:
    """``n`` uniformly random actions scaled to [-1, 1] (from the action space's own RNG, as SB3 does)."""
    low, high = action_space.low, action_space.high
    return 2.0 * ((np.array([action_space.sample() for _ in range(n)]) - low) / (high - low)) - 1.0


class BestQ(ActingRule):
    """
    The paper's rule, eq. (8)-(9): SEARCH the ``n_neighbors`` nearest rows and take the stored action
    of the one with the highest q (the first on ties). Before any index exists the action is uniform.
    """

    name = "q"

    def __init__(self, action_space: spaces.Box, embed: Embed, n_neighbors: int = 10):
        super().__init__(action_space, embed, n_neighbors)
        self._warned_random = False

    def neighbors(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SEARCH the memory for the ``n_neighbors`` nearest rows of each observation: ``(keys, similarities)``."""
        if self.memory is None:
            raise RuntimeError("the policy has no memory attached: use it through the ANQ algorithm.")
        return self.memory.search(self.embed(observations), self.n_neighbors, normalized=True)

    def act(self, observations: np.ndarray) -> Decision:
        keys, sims = self.neighbors(observations)
        memory = self.memory
        assert memory is not None
        n = len(keys)
        if n == 1 and min(keys[0].tolist()) >= 0:  # one env step, every neighbour found: kept lean
            chosen = keys[:, memory.q_of(keys[0]).argmax()]
            return Decision(memory.action_of(chosen), chosen, keys, sims, "q")
        if (keys >= 0).all():
            chosen = keys[np.arange(n), np.argmax(memory.q_of(keys), axis=1)]
            return Decision(memory.action_of(chosen), chosen, keys, sims, "q")
        found = keys >= 0
        rows_with = found.any(axis=1)
        q = np.where(found, memory.q_of(np.where(found, keys, 0)), -np.inf)  # a missing neighbour never wins
        picked = keys[np.arange(n), np.argmax(q, axis=1)]
        chosen = np.where(rows_with, picked, -1)
        actions = np.empty((n, self.action_space.shape[0]), dtype=np.float32)
        actions[rows_with] = memory.action_of(picked[rows_with])
        if not rows_with.all():  # no neighbour at all (nothing indexed yet)
            if not memory.is_indexed and not self._warned_random:
                warnings.warn(
                    "ANQ acts uniformly at random (also with deterministic=True): no learning phase has run yet, "
                    "so the memory has no index to act from. The first phase comes after train_freq env steps "
                    "of learn(); train longer or lower train_freq.",
                    stacklevel=4,
                )
                self._warned_random = True
            actions[~rows_with] = uniform_actions(self.action_space, int((~rows_with).sum()))
        return Decision(actions, chosen, keys, sims, "q")


class EliteEpisodes:
    """
    The best stored episodes, as :class:`EliteRule` replays them: the rows of the ``elite_episodes``
    finished episodes of highest return, with their observations standardised by the memory's mean
    and std at the learning phase that chose them (the Euclidean distance of those is the rule's
    nearness).

    :param keys: the elite rows' memory keys
    :param observations: their observations (as the policy sees them), ``(m, obs_dim)``
    :param actions: their stored (scaled) actions
    :param returns: the return of each row's episode
    :param episode_ids: each row's episode
    :param mean: per-dimension mean of the memory's observations at the phase
    :param std: their standard deviation
    """

    def __init__(self, keys: np.ndarray, observations: np.ndarray, actions: np.ndarray, returns: np.ndarray,
                 episode_ids: np.ndarray, mean: np.ndarray, std: np.ndarray):
        self.keys = np.asarray(keys, dtype=np.int64)
        self.observations = np.asarray(observations, dtype=np.float32).reshape(len(self.keys), -1)
        self.actions = np.asarray(actions, dtype=np.float32)
        self.returns = np.asarray(returns, dtype=np.float64)
        self.episode_ids = np.asarray(episode_ids, dtype=np.int64)
        self.mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        self.std = np.maximum(np.asarray(std, dtype=np.float64).reshape(-1), 1e-6)
        self._points = ((self.observations - self.mean) / self.std).astype(np.float32)
        self._sq_norms = np.einsum("ij,ij->i", self._points, self._points)

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def n_episodes(self) -> int:
        """How many episodes the elite rows come from."""
        return len(np.unique(self.episode_ids))

    def standardize(self, observations: np.ndarray) -> np.ndarray:
        """Observations in the elite's coordinates (float64): minus the phase's mean, over its std."""
        return (np.asarray(observations, dtype=np.float64).reshape(len(observations), -1) - self.mean) / self.std

    def nearest(self, observations: np.ndarray, k: int, standardized: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """
        The ``k`` nearest elite rows of each observation: ``(positions in the elite (n, k), distances
        (n, k))``, nearest first. ``standardized``: ``standardize(observations)``, when the caller has it.
        """
        z = (self.standardize(observations) if standardized is None else standardized).astype(np.float32)
        # |z|^2 - 2 z.p + |p|^2, clipped at 0, in place: one (n, m) array instead of four (every env step).
        sq = (2 * z) @ self._points.T
        np.subtract(np.einsum("ij,ij->i", z, z)[:, None], sq, out=sq)
        sq += self._sq_norms
        np.maximum(sq, 0.0, out=sq)
        k = min(int(k), len(self.keys))
        near = np.argpartition(sq, k - 1, axis=1)[:, :k] if k < len(self.keys) else np.tile(np.arange(k), (len(z), 1))
        rows = np.arange(len(z))[:, None]
        near = near[rows, np.argsort(sq[rows, near], axis=1, kind="stable")]
        return near, np.sqrt(sq[rows, near])

    def regression_weights(self, observations: np.ndarray, k: int, ridge: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Locally weighted linear regression of the action on the state over the ``k`` nearest elite
        rows (Atkeson, Moore & Schaal 1997): fit ``a_j = b + K (z_j - z)`` with tricube weights of
        the distance and a ridge penalty on ``K``, and act with ``b``. ``b`` is linear in the stored
        actions, ``b = sum_j w_j a_j``: this returns ``(near (n, k), distances (n, k), w (n, k))``.
        """
        z = self.standardize(observations)
        near, distances = self.nearest(observations, k, standardized=z)
        design = np.empty(near.shape + (z.shape[1] + 1,))  # (n, k, d + 1): 1, z_j - z
        design[:, :, 0] = 1.0
        np.subtract(self._points[near], z[:, None, :], out=design[:, :, 1:])
        scale = np.maximum(distances[:, -1:], 1e-9) * 1.0001
        kernel = (1 - np.minimum(distances / scale, 1.0) ** 3) ** 3  # tricube
        weighted = design * kernel[:, :, None]
        gram = np.einsum("nki,nkj->nij", weighted, design)
        gram += _ridge_penalty(design.shape[2], ridge)
        rows = np.linalg.solve(gram, np.transpose(weighted, (0, 2, 1)))  # (n, d + 1, k)
        return near, distances, rows[:, 0, :]

    def without(self, keys: np.ndarray) -> EliteEpisodes | None:
        """The elite less the rows ``keys`` (``forget``); None when nothing is left."""
        kept = ~np.isin(self.keys, keys)
        if not kept.any():
            return None
        return EliteEpisodes(self.keys[kept], self.observations[kept], self.actions[kept], self.returns[kept],
                             self.episode_ids[kept], self.mean, self.std)


@functools.cache
def _ridge_penalty(size: int, ridge: float) -> np.ndarray:
    """``ridge`` on the gains' diagonal; the intercept is not shrunk: the weights sum to 1."""
    penalty = np.eye(size) * ridge
    penalty[0, 0] = 0.0
    penalty.setflags(write=False)
    return penalty


class EliteRule(ActingRule):
    """
    Act from the best stored episodes (not in the paper). After each learning phase (``refresh``)
    the ``elite_episodes`` finished episodes of highest return become the elite; the deterministic
    policy then takes the stored action of the elite row nearest to the state (``elite_neighbors=1``)
    or a locally weighted linear regression over the ``elite_neighbors`` nearest, ``clip(sum_j w_j
    a_j)``: a closed-loop replay of the best behaviour stored. At the first step of each exploring
    episode a draw decides whether the episode follows the elite (probability ``elite_fraction``) or
    the paper's rule (:class:`BestQ`), which keeps other behaviour coming into the memory. Until the
    first refresh the rule is the paper's.

    :param elite_episodes: how many of the best finished episodes stored make the elite
    :param elite_neighbors: 1: the nearest elite row's action; k > 1: the regression over the k nearest
    :param elite_fraction: the share of exploring episodes that follow the elite, in [0, 1]
    """

    def __init__(self, action_space: spaces.Box, embed: Embed, n_neighbors: int = 10, elite_episodes: int = 10,
                 elite_neighbors: int = 1, elite_fraction: float = 0.8):
        super().__init__(action_space, embed, n_neighbors)
        for name, value in (("elite_episodes", elite_episodes), ("elite_neighbors", elite_neighbors)):
            if int(value) < 1:
                raise ValueError(f"{name} must be at least 1, got {value}.")
        if not 0.0 <= float(elite_fraction) <= 1.0:
            raise ValueError(f"elite_fraction must lie in [0, 1], got {elite_fraction}.")
        self.elite_episodes, self.elite_neighbors = int(elite_episodes), int(elite_neighbors)
        self.elite_fraction = float(elite_fraction)
        self.paper = BestQ(action_space, embed, n_neighbors)
        self.elite: EliteEpisodes | None = None
        self.following = np.zeros(0, dtype=bool)  # per env: does its current episode follow the elite?

    @property
    def name(self) -> str:  # type: ignore[override]
        return "elite regression" if self.elite_neighbors > 1 else "elite"

    def attach(self, memory: KeyValueMemory, rng: np.random.Generator | None = None) -> None:
        super().attach(memory, rng)
        self.paper.attach(memory, rng)

    def act(self, observations: np.ndarray) -> Decision:
        elite = self.elite
        if elite is None:
            return self.paper.act(observations)
        if self.elite_neighbors == 1:
            near, distances = elite.nearest(observations, self.n_neighbors)
            return Decision(elite.actions[near[:, 0]], elite.keys[near[:, 0]], elite.keys[near],
                            (-distances).astype(np.float32), "elite")
        near, distances, weights = elite.regression_weights(observations, self.elite_neighbors)
        weighted_sum = np.einsum("nk,nka->na", weights, elite.actions[near])
        actions = weighted_sum.astype(np.float32)
        np.minimum(actions, 1.0, out=actions)  # the clip, after the cast: the same floats as before it
        np.maximum(actions, -1.0, out=actions)
        chosen = elite.keys[near[np.arange(len(near)), weights.argmax(axis=1)]]
        return Decision(actions, chosen, elite.keys[near], (-distances).astype(np.float32), "elite regression",
                        weights.astype(np.float32), weighted_sum)

    def explore(self, observations: np.ndarray) -> np.ndarray:
        if self.elite is None:
            return self.paper.act(observations).actions
        following = self._following(len(observations))
        if not following.any():
            return self.paper.act(observations).actions
        if following.all():
            return self.act(observations).actions
        actions = self.paper.act(observations).actions.copy()
        actions[following] = self.act(observations[following]).actions
        return actions

    def _following(self, n_envs: int) -> np.ndarray:
        """Which envs' current episodes follow the elite, drawn at each episode's first step."""
        if len(self.following) != n_envs:
            self.following = np.zeros(n_envs, dtype=bool)
        starts = self.memory.steps_into_episode() == 0  # type: ignore[union-attr]
        if starts.any():
            if self.rng is None:
                raise RuntimeError("the elite rule draws which episodes follow it from the algorithm's random stream: none attached.")
            self.following[starts] = self.rng.random(int(starts.sum())) < self.elite_fraction
        return self.following

    def refresh(self, keys: np.ndarray, rows: dict[str, np.ndarray], observations: np.ndarray) -> dict[str, float]:
        positions, returns = self.rank_episodes(keys)
        if not len(positions):
            return {}
        self.elite = EliteEpisodes(keys[positions], observations[positions], self.memory.action_of(keys[positions]),
                                   returns, rows["episode_id"][positions], observations.mean(axis=0), observations.std(axis=0))
        return {"elite_rows": len(self.elite), "elite_return_min": float(returns.min()),
                "elite_return_max": float(returns.max())}

    def rank_episodes(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        The elite's ranking: the ``elite_episodes`` finished episodes of highest return among the live
        rows ``keys``, as ``(positions in keys of their rows, each row's episode return)``.
        """
        assert self.memory is not None
        return self.memory.best_episodes(keys, self.elite_episodes)

    def forget(self, keys: np.ndarray) -> None:
        if self.elite is not None:
            self.elite = self.elite.without(keys)

    def state_dict(self) -> dict[str, Any]:
        return {"elite": self.elite, "following": self.following.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.elite, self.following = state["elite"], np.asarray(state["following"], dtype=bool).copy()


SIGNS = (1.0, -1.0)  # the two sides of an antithetic pair: M + nu delta and M - nu delta


class EliteARS(EliteRule):
    """
    The elite regression plus a linear correction of the state (not in the paper), improved by
    Augmented Random Search (ARS V2-t, Mania et al. 2018). The deterministic action is ``clip(sum_j
    w_j a_j + M z)``: :class:`EliteRule`'s weighted sum over the stored rows plus a matrix ``M``
    (action_dim x obs_dim, zero at first) times ``z``, the state standardised by the elite's statistics.
    Each exploring episode that follows the elite runs one side of an antithetic pair, ``M + nu delta_i``
    or ``M - nu delta_i`` (``delta_i`` standard normal, ``n_directions`` of them a batch), under the
    algorithm's action noise. When the batch's ``2 n_directions`` episodes have ended, their returns
    update ``M += alpha / (b sigma_R) sum_i (r_i+ - r_i-) delta_i`` over the ``b = top_directions``
    directions of best ``max(r_i+, r_i-)``, ``sigma_R`` the std of those returns. The defaults are ARS's
    Hopper settings. Every decision carries ``M z`` (``Decision.correction``), and ``correction`` is ``M``.

    :param elite_neighbors: the elite rows of the regression (at least 2)
    :param n_directions: perturbations a batch (ARS's N)
    :param top_directions: the best of them used in the update (b)
    :param step_size: alpha
    :param exploration: nu, the perturbations' scale
    """

    def __init__(self, action_space: spaces.Box, embed: Embed, n_neighbors: int = 10, elite_neighbors: int = 16,
                 n_directions: int = 8, top_directions: int = 4, step_size: float = 0.01, exploration: float = 0.025,
                 **elite_kwargs: Any):
        super().__init__(action_space, embed, n_neighbors, elite_neighbors=elite_neighbors, **elite_kwargs)
        if self.elite_neighbors < 2:
            raise ValueError(f"elite_ars corrects the elite's regression: elite_neighbors must be at least 2, got {elite_neighbors}.")
        if not 1 <= int(top_directions) <= int(n_directions):
            raise ValueError(f"top_directions must lie in [1, n_directions], got {top_directions} and {n_directions}.")
        for name, value in (("step_size", step_size), ("exploration", exploration)):
            if not float(value) > 0:
                raise ValueError(f"{name} must be positive, got {value}.")
        self.n_directions, self.top_directions = int(n_directions), int(top_directions)
        self.step_size, self.exploration = float(step_size), float(exploration)
        self.correction: np.ndarray | None = None  # M, (action_dim, obs_dim)
        self.updates = 0  # ARS steps taken
        self.directions: np.ndarray | None = None  # the batch's delta_i, (N, action_dim, obs_dim)
        self.results = np.full((self.n_directions, 2), np.nan)  # r_i+ and r_i-
        self.pending: list[tuple[int, int]] = []  # (direction, side) not yet run
        self.running: dict[int, tuple[int, int, int]] = {}  # env -> (direction, side, episode id)

    def _new_batch(self) -> None:
        assert self.correction is not None and self.rng is not None
        self.directions = self.rng.standard_normal((self.n_directions, *self.correction.shape))
        self.results[:] = np.nan
        self.pending = [(i, side) for i in range(self.n_directions) for side in (0, 1)]
        self.running = {}

    def refresh(self, keys: np.ndarray, rows: dict[str, np.ndarray], observations: np.ndarray) -> dict[str, float]:
        logged = super().refresh(keys, rows, observations)
        if self.elite is not None and self.correction is None:
            self.correction = np.zeros((self.action_space.shape[0], self.elite.observations.shape[1]))
        if self.correction is not None and self.directions is None:  # the first batch, or the first after a load
            self._new_batch()
        if self.correction is not None:
            logged.update(ars_updates=self.updates, ars_correction_norm=float(np.linalg.norm(self.correction)))
        return logged

    def _correct(self, decision: Decision, observations: np.ndarray, gains: np.ndarray) -> Decision:
        """``decision`` with ``gains z`` added before the clip (gains: (a, d), or one per observation)."""
        assert self.elite is not None and decision.weighted_sum is not None
        z = self.elite.standardize(observations)
        correction = z @ gains.T if gains.ndim == 2 else np.einsum("nad,nd->na", gains, z)
        actions = np.clip(decision.weighted_sum + correction, -1.0, 1.0).astype(np.float32)
        return decision._replace(actions=actions, correction=correction)

    def act(self, observations: np.ndarray) -> Decision:
        decision = super().act(observations)
        if self.elite is None or self.correction is None:
            return decision
        return self._correct(decision, observations, self.correction)

    def explore(self, observations: np.ndarray) -> np.ndarray:
        if self.elite is None or self.correction is None:
            return super().explore(observations)
        following = self._following(len(observations))
        actions = np.empty((len(observations), self.action_space.shape[0]), dtype=np.float32)
        if not following.all():
            actions[~following] = self.paper.act(observations[~following]).actions
        envs = np.flatnonzero(following)
        if len(envs):
            gains = np.repeat(self.correction[None], len(envs), axis=0)
            for row, env in enumerate(envs):
                if env in self.running:
                    direction, side, _ = self.running[env]
                    gains[row] += SIGNS[side] * self.exploration * self.directions[direction]  # type: ignore[index]
            actions[envs] = self._correct(EliteRule.act(self, observations[envs]), observations[envs], gains).actions
        return actions

    def _following(self, n_envs: int) -> np.ndarray:
        """:class:`EliteRule`'s draw, and each elite-following episode's side of a pair (returns recorded as episodes end)."""
        memory = self.memory
        assert memory is not None
        starts = np.flatnonzero(memory.steps_into_episode() == 0)
        for env in starts:  # the env's previous episode has ended: record its side's return
            if int(env) in self.running:
                direction, side, episode = self.running.pop(int(env))
                self.results[direction, side] = self.score(episode)
                if not np.isnan(self.results).any():  # the batch is complete
                    self._update()
        following = super()._following(n_envs)
        if not len(starts):  # most env steps: no episode began, nothing to assign
            return following
        episodes = memory.current_episodes()
        for env in starts:
            if following[env] and self.pending and self.correction is not None:
                direction, side = self.pending.pop(0)
                self.running[int(env)] = (direction, side, int(episodes[env]))
        return following

    def score(self, episode: int) -> float:
        """ARS's score of a perturbed episode that has ended: its return."""
        assert self.memory is not None
        return self.memory.episode_return(episode)

    def _update(self) -> None:
        """ARS V2-t's step from the batch's returns, then a new batch."""
        assert self.correction is not None and self.directions is not None
        best = np.argsort(-self.results.max(axis=1), kind="stable")[: self.top_directions]
        sigma = float(self.results[best].std())
        if sigma > 0:
            differences = self.results[best, 0] - self.results[best, 1]
            self.correction += self.step_size / (self.top_directions * sigma) * np.einsum(
                "n,nad->ad", differences, self.directions[best])
        self.updates += 1
        self._new_batch()

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "correction": self.correction, "updates": self.updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.correction, self.updates = state["correction"], int(state["updates"])
        self.directions = None  # a batch interrupted by the save is dropped: the next refresh draws a new one


#: The rules by the names ``policy_kwargs=dict(acting_rule=...)`` takes (a class works as well).
ACTING_RULES: dict[str, type[ActingRule]] = {"best_q": BestQ, "elite": EliteRule, "elite_ars": EliteARS}


def rule_class(acting_rule: str | type[ActingRule]) -> type[ActingRule]:
    """
    The class of ``acting_rule``: a name of :data:`ACTING_RULES`, an :class:`ActingRule` subclass, or
    its import path ``"package.module.Class"`` (how a zoo entry's ``policy_kwargs`` string names a rule
    of its own, as the zoo's ``env_wrapper`` names a wrapper).
    """
    if isinstance(acting_rule, str) and acting_rule not in ACTING_RULES and "." in acting_rule:
        module_name, _, class_name = acting_rule.rpartition(".")
        try:
            acting_rule = getattr(importlib.import_module(module_name), class_name)
        except (ImportError, AttributeError) as error:
            raise ValueError(f"acting_rule {acting_rule!r}: cannot import it ({error}).") from None
    if isinstance(acting_rule, str):
        if acting_rule not in ACTING_RULES:
            raise ValueError(f"acting_rule must be one of {sorted(ACTING_RULES)} or an ActingRule subclass, got {acting_rule!r}.")
        return ACTING_RULES[acting_rule]
    if not (isinstance(acting_rule, type) and issubclass(acting_rule, ActingRule)):
        raise ValueError(f"acting_rule must be one of {sorted(ACTING_RULES)} or an ActingRule subclass, got {acting_rule!r}.")
    return acting_rule

"""The elite rule (not in the paper): acting from the best stored episodes."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_anq.anq.acting.base import ActingRule, Decision, Embed, RuleDescription
from sb3_anq.anq.acting.best_q import BestQ
from sb3_anq.memory import KeyValueMemory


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


#: What the elite's nearness is (an explanation's similarity under the elite rules is minus it).
DISTANCE_NOTE = (
    "distance: between this state and the row's state, the Euclidean distance of the observations with each "
    "dimension standardised by the memory's mean and standard deviation at the last learning phase "
    "(the explanation's similarity is minus it, so that larger is nearer under every rule)")


def _among(keys: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Which of ``keys`` are in ``wanted`` (a few: one search of each key among them, faster than ``np.isin`` here)."""
    wanted = np.unique(wanted)
    return wanted[np.minimum(np.searchsorted(wanted, keys), len(wanted) - 1)] == keys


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

    def describe(self, decision: Decision | None = None) -> RuleDescription:
        elite = self.elite
        if elite is None:  # the paper's rule acts until the first refresh
            return self.paper.describe(decision)
        n_episodes = elite.n_episodes
        used = slice(None) if decision is None else _among(elite.keys, decision.keys)  # not a dict of every elite row
        words = RuleDescription(
            policy=f"in each state it repeats the action taken in the most similar state of its {n_episodes} best stored episodes",
            evidence="nearest states of my best episodes (the finished episodes of highest return in my memory)",
            chosen="the nearest of them", nearness="distance", nearness_sign=-1.0, nearness_note=DISTANCE_NOTE,
            facts=(("best episodes (the elite)", f"{n_episodes} episodes, {len(elite)} rows, returns "
                                                 f"{elite.returns.min():.1f} to {elite.returns.max():.1f}"),),
            row_values={"episode return": dict(zip(elite.keys[used].tolist(), elite.returns[used].tolist()))})
        if self.elite_neighbors == 1:
            return words
        return words._replace(
            policy=(f"in each state it combines the actions taken in the {self.elite_neighbors} most similar states of its "
                    f"{n_episodes} best stored episodes (a locally weighted regression on the state: the action is "
                    "the weighted sum of their stored actions, clipped to the action bounds)"),
            weights="a locally weighted linear regression of the action on the state, evaluated here")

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
        following = self._followers(len(observations))
        if not following.any():
            return self.paper.act(observations).actions
        if following.all():
            return self.act(observations).actions
        actions = self.paper.act(observations).actions.copy()
        actions[following] = self.act(observations[following]).actions
        return actions

    def episodes_ended(self, envs: np.ndarray, episodes: np.ndarray, returns: np.ndarray) -> None:
        if self.elite is not None:
            self._begin_episodes(envs)

    def _begin_episodes(self, envs: np.ndarray) -> None:
        """The envs ``envs`` begin an episode: draw which of them follow the elite in it."""
        following = self._followers(self.memory.n_envs)  # type: ignore[union-attr]
        if len(envs):
            if self.rng is None:
                raise RuntimeError("the elite rule draws which episodes follow it from the algorithm's random stream: none attached.")
            following[envs] = self.rng.random(len(envs)) < self.elite_fraction

    def _followers(self, n_envs: int) -> np.ndarray:
        """Per env: does its current episode follow the elite (none, for a number of envs not seen before)."""
        if len(self.following) != n_envs:
            self.following = np.zeros(n_envs, dtype=bool)
        return self.following

    def refresh(self, keys: np.ndarray, rows: dict[str, np.ndarray], observations: np.ndarray) -> dict[str, float]:
        first = self.elite is None
        logged = self._choose_elite(keys, rows, observations)
        if first and self.elite is not None:  # the envs whose last step ended an episode begin one with the elite
            self._begin_episodes(np.flatnonzero(self.memory.steps_into_episode() == 0))  # type: ignore[union-attr]
        return logged

    def _choose_elite(self, keys: np.ndarray, rows: dict[str, np.ndarray], observations: np.ndarray) -> dict[str, float]:
        """The elite from the memory's live rows ``keys``, as ``refresh`` takes them; returns what to log."""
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

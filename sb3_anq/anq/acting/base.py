"""The seam between the policy and its acting rules: :class:`Decision` and :class:`ActingRule`."""

from __future__ import annotations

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
    ``learn``); ``episodes_ended`` is told by ``learn`` which envs' episodes ended at a step (where a
    rule learns from whole episodes); ``refresh`` is Algorithm 1's last step (after policy evaluation);
    ``forget`` drops rows.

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

    def episodes_ended(self, envs: np.ndarray, episodes: np.ndarray, returns: np.ndarray) -> None:
        """
        At the env step that ended them, once its rows are APPENDed: the episodes ``episodes`` (their
        ``episode_id`` in the memory) of the envs ``envs`` ended, with ``returns`` (the sums of their
        stored rewards). The envs' next steps begin new episodes.
        """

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

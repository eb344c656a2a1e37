"""The seam between the policy and its acting rules: :class:`Decision` and :class:`ActingRule`."""

from __future__ import annotations

from collections.abc import Callable, Mapping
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
    or ``clip(weighted_sum + correction, -1, 1)`` where the rule adds a correction. Every number here
    is in scaled units (the action bounds mapped to [-1, 1], as the memory stores actions): the rule
    computes there, and the policy unscales the result to the env's bounds. These fields alone say
    how an action was formed; an explanation words them with the rule's :meth:`ActingRule.describe`.
    """

    actions: np.ndarray  #: (n, action_dim), scaled to [-1, 1]
    chosen: np.ndarray  #: (n,) key of the row whose action was taken (or of largest weight); -1: random
    keys: np.ndarray  #: (n, k) the rows used as evidence, nearest first (-1: none)
    #: (n, k) the rule's nearness of each row, larger is nearer (its meaning: ``RuleDescription.nearness``)
    similarities: np.ndarray
    rule: str  #: the name of the rule that decided (``ActingRule.name``)
    weights: np.ndarray | None = None  #: (n, k) each row's weight in the action
    #: (n, action_dim) the sum before the clip (scaled units); given whenever ``weights`` is
    weighted_sum: np.ndarray | None = None
    #: (n, action_dim) a term added to ``weighted_sum`` before the clip (scaled units; :class:`EliteARS`: ``M z - sum_j w_j c_j``)
    correction: np.ndarray | None = None


class RuleDescription(NamedTuple):
    """
    How a rule's decisions read in words: what an explanation's text, the report and the viewer say
    beside the numbers of a :class:`Decision` (which alone say how the action was formed, and are
    shown whatever the words). Each is a phrase that fits the sentence its comment gives.
    """

    #: "ANQ's policy is its memory: in each state it ..." (how the deterministic policy acts)
    policy: str = "in each state it forms the action from memory rows by its acting rule"
    #: "in 10 <evidence>", "the actions I took in the 10 <evidence>": what the rows ``keys`` are
    evidence: str = "memory rows the rule used"
    #: "this is what I did in <chosen>" (``weights is None``): why the row ``chosen`` is the one
    chosen: str = "the row the rule chose"
    #: "My action combines ...: <weights>" (``weights`` given): what the weights are
    weights: str = "the rule's weights"
    #: what ``Decision.similarities`` is called, and its sign: the number shown is ``nearness_sign * similarity``
    nearness: str = "similarity"
    nearness_sign: float = 1.0
    nearness_note: str = ""  #: how the nearness is measured, a sentence (empty: nothing to add)
    correction: str = "correction"  #: the symbol of ``Decision.correction`` in formulas
    correction_note: str = "the rule's correction"  #: what it is, in words
    facts: tuple[tuple[str, str], ...] = ()  #: more lines of the report's facts table (name, value)
    #: values the rule gives some rows, by key (the elite: each row's episode return), shown as columns
    row_values: Mapping[str, Mapping[int, float]] = {}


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

    def describe(self, decision: Decision | None = None) -> RuleDescription:
        """
        How ``decision`` (which this rule just made: None, a decision it would make now) reads in
        words. An explanation shows its numbers exactly whatever this says; a rule overrides it for
        words of its own (the default names nothing the rule does not say).
        """
        return RuleDescription()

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

"""The paper's acting rule, eq. (8)-(9)."""

from __future__ import annotations

import warnings

import numpy as np
from gymnasium import spaces

from sb3_anq.anq.acting.base import ActingRule, Decision, Embed, RuleDescription, uniform_actions


class BestQ(ActingRule):
    """
    The paper's rule, eq. (8)-(9): SEARCH the ``n_neighbors`` nearest rows and take the stored action
    of the one with the highest q (the first on ties). Before any index exists the action is uniform.
    """

    name = "q"

    def __init__(self, action_space: spaces.Box, embed: Embed, n_neighbors: int = 10):
        super().__init__(action_space, embed, n_neighbors)
        self._warned_random: set[bool] = set()

    def describe(self, decision: Decision | None = None) -> RuleDescription:
        return RuleDescription(
            policy=("in each state it retrieves the most similar past states and repeats the action taken in the one "
                    "worth the most (the highest q)"),
            evidence="similar past states", chosen="the one that turned out best (the highest q among the neighbours)",
            nearness="similarity", nearness_note="similarity: the cosine similarity of the Sim-Encoder's embeddings")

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
        if not rows_with.all():  # no live row to act from: nothing indexed yet, or every indexed row gone
            self._warn_random(memory.is_indexed)
            actions[~rows_with] = uniform_actions(self.action_space, int((~rows_with).sum()))
        return Decision(actions, chosen, keys, sims, "q")

    def _warn_random(self, indexed: bool) -> None:
        """Say once per cause why some actions are uniformly random."""
        if indexed in self._warned_random:
            return
        self._warned_random.add(indexed)
        if not indexed:
            why = ("no learning phase has completed yet, so the memory has no index to act from. The first phase comes "
                   "after train_freq env steps of learn(); train longer or lower train_freq.")
        else:
            why = ("every row of the memory's index was overwritten or forgotten since the last learning phase, so no "
                   "stored row is found to act from until the next phase indexes the rows stored since; a buffer_size "
                   "larger than train_freq keeps some indexed rows.")
        warnings.warn(f"ANQ acts uniformly at random (also with deterministic=True): {why}", stacklevel=5)

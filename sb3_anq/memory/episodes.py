"""The episode chains of the stored rows: row t and the row that follows it in its episode.

One walker over them, pure numpy and vectorised over rows: a row's successor is the stored row of
the same episode at the next step (-1 at the last stored row of a chain: the episode's end, or a
row trimmed or forgotten). From it: the row whose s_t is a row's s_t+1 (``next_state_rows``), the
discounted return of what followed each row (``returns``), the terms of the trajectory lower bound
(``trajectory_terms``), and the episodes with the highest return (``best_episodes``).
"""

from __future__ import annotations

import numpy as np


class EpisodeChains:
    """
    The chains of rows ``(episode_ids, episode_steps)`` (one entry per row, in any order; episode ids
    are unique across envs).

    :ivar successors: for each row, the position of the row with the same episode id and the next step, or -1
    """

    def __init__(self, episode_ids: np.ndarray, episode_steps: np.ndarray):
        episode_ids, episode_steps = np.asarray(episode_ids), np.asarray(episode_steps)
        n = len(episode_ids)
        self._order = np.lexsort((episode_steps, episode_ids))  # chains are runs of this order
        episodes, steps = episode_ids[self._order], episode_steps[self._order]
        self._follows = (episodes[1:] == episodes[:-1]) & (steps[1:] == steps[:-1] + 1)
        self.successors = np.full(n, -1, dtype=np.int64)
        self.successors[self._order[:-1][self._follows]] = self._order[1:][self._follows]

    def next_state_rows(self, observations: np.ndarray, next_observations: np.ndarray, slots: np.ndarray | None = None) -> np.ndarray:
        """``next_state_rows(self.successors, observations, next_observations, slots)``."""
        return next_state_rows(self.successors, observations, next_observations, slots)

    def returns(self, rewards: np.ndarray, terminated: np.ndarray, gamma: float) -> np.ndarray:
        """
        Discounted return from each row to the last stored row of its chain, without bootstrap
        (a Monte-Carlo sample of q under the behaviour policy), float32. One numpy step per
        position-from-the-end: the cost grows with the chain length, not the number of rows.
        """
        n = len(rewards)
        if n == 0:
            return np.zeros(0, dtype=np.float32)
        order = self._order
        r = np.asarray(rewards, dtype=np.float64)[order]
        term = np.asarray(terminated, dtype=bool)[order]
        # Position of each row's chain end in the sorted order, and how many rows follow it there.
        starts = np.flatnonzero(np.r_[True, ~self._follows])
        ends = np.r_[starts[1:], n] - 1
        remaining = np.repeat(ends, np.diff(np.r_[starts, n])) - np.arange(n)
        g = r.copy()
        by_level = np.argsort(remaining, kind="stable")
        level_bounds = np.searchsorted(remaining[by_level], np.arange(1, remaining.max() + 2))
        for level in range(1, int(remaining.max()) + 1):
            rows = by_level[level_bounds[level - 1] : level_bounds[level]]
            g[rows] = r[rows] + gamma * (~term[rows]) * g[rows + 1]  # no bootstrap past a termination
        returns = np.zeros(n, dtype=np.float64)
        returns[order] = g
        return returns.astype(np.float32)

    def trajectory_terms(self, rewards: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``trajectory_terms(self.successors, rewards, gamma)``."""
        return trajectory_terms(self.successors, rewards, gamma)


def next_state_rows(
    successors: np.ndarray, observations: np.ndarray, next_observations: np.ndarray, slots: np.ndarray | None = None
) -> np.ndarray:
    """
    For each row, its successor where that row's s_t is this row's s_t+1 bit for bit (checked, not
    assumed: an s_t+1 can differ, e.g. unnormalised by VecNormalize), or -1. ``slots``: where the
    rows lie in the columns ``observations`` and ``next_observations`` (default: row i at i).
    """
    found = successors >= 0
    rows, next_rows = np.flatnonzero(found), successors[found]
    if slots is not None:
        rows, next_rows = slots[rows], slots[next_rows]
    same = _bits(next_observations[rows]) == _bits(observations[next_rows])
    found[found] = same.all(axis=1)
    return np.where(found, successors, -1)


def trajectory_terms(successors: np.ndarray, rewards: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    For every row t, along the chain of its stored successors to the last stored row E of the chain:
    ``partial[t] = sum_{i=t}^{E-1} gamma**(i-t) r_i``, ``discount[t] = gamma**(E-t)`` and ``end[t] = E``,
    so that ``G_t = partial[t] + discount[t] * q[E]`` is the discounted return of what actually followed
    row t, bootstrapped at the chain's end by q (E's own q is ``r_E`` where E terminated: then G is
    the Monte-Carlo return). A row that ends its chain has ``end[t] == t`` and no bound.

    Pointer doubling: ``log2`` of the longest chain vectorised steps, not one per step.
    """
    n = len(successors)
    succ = np.asarray(successors, dtype=np.int64)
    has_next = succ >= 0
    end = np.where(has_next, succ, np.arange(n))
    partial = np.where(has_next, np.asarray(rewards, dtype=np.float64), 0.0)
    discount = np.where(has_next, float(gamma), 1.0)
    while n:
        moving = end[end] != end
        if not moving.any():
            break
        nxt = end[moving]
        partial[moving] = partial[moving] + discount[moving] * partial[nxt]
        discount[moving] = discount[moving] * discount[nxt]
        end[moving] = end[nxt]
    return partial.astype(np.float32), discount.astype(np.float32), end


def episode_returns(
    episode_ids: np.ndarray, episode_steps: np.ndarray, rewards: np.ndarray, terminated: np.ndarray, gamma: float
) -> np.ndarray:
    """``EpisodeChains(episode_ids, episode_steps).returns(rewards, terminated, gamma)``: the start values of new rows' q."""
    return EpisodeChains(episode_ids, episode_steps).returns(rewards, terminated, gamma)


def best_episodes(episode_ids: np.ndarray, rewards: np.ndarray, finished: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """
    The ``n`` episodes among the rows with the highest return (the sum of their rewards) that
    ``finished`` marks as ended at one of their rows: ``(positions of their rows, each row's episode
    return)``. Ties keep the lower episode id first.
    """
    episodes, order = np.unique(episode_ids, return_inverse=True)
    totals = np.bincount(order, weights=np.asarray(rewards, dtype=np.float64), minlength=len(episodes))
    ended = np.zeros(len(episodes), dtype=bool)
    np.logical_or.at(ended, order, finished)
    ranked = np.flatnonzero(ended)[np.argsort(-totals[ended], kind="stable")][: int(n)]
    positions = np.flatnonzero(np.isin(order, ranked))
    return positions, totals[order[positions]]


def _bits(observations: np.ndarray) -> np.ndarray:
    """``(n, -1)`` uint32 view of float32 rows: equality of the bits, not of the values (-0.0 is not 0.0)."""
    flat = np.ascontiguousarray(observations, dtype=np.float32)
    return flat.reshape(len(flat), int(np.prod(flat.shape[1:]))).view(np.uint32)

"""Policy evaluation in memory (paper section 3.3): batch Q iteration over every stored row."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sb3_anq.memory.episodes import trajectory_terms

LOWER_BOUNDS = ("none", "trajectory")


class QIterationResult(NamedTuple):
    q_values: np.ndarray  # (n_rows,) the converged q of every row
    n_iterations: int  # sweeps done
    max_change: float  # largest |q_new - q_old| of the last sweep
    converged: bool  # max_change < tolerance


def iterate_q(
    rewards: np.ndarray,
    terminated: np.ndarray,
    neighbor_rows: np.ndarray,
    q_init: np.ndarray,
    gamma: float,
    tolerance: float,
    max_iterations: int,
    successors: np.ndarray | None = None,
) -> QIterationResult:
    """
    Iterate eq. (6)-(7) over all rows at once until the largest change is below ``tolerance``:

        v(s_t+1) = mean_n q[neighbours of s_t+1]        # eq. (6)
        q(s_t, a_t) = r_t + gamma * v(s_t+1)            # eq. (7); no bootstrap after a termination

    A time-limit truncation is not a termination: it bootstraps like any other step.

    :param rewards: ``(n,)`` r_t of each row
    :param terminated: ``(n,)`` True where s_t+1 is terminal
    :param neighbor_rows: ``(n, k)`` row positions (into the arrays above) of the neighbours of each
        row's s_t+1, ``-1`` where a neighbour is missing; a row with no neighbour gets v = 0
    :param q_init: ``(n,)`` starting q (any values: with gamma < 1 the iteration is a contraction,
        the start only changes how many sweeps are needed)
    :param successors: ``(n,)`` position of the row that follows each row in its stored episode, -1
        at the last stored row (``KeyValueMemory.successor_positions``). Given, each sweep also takes the
        trajectory lower bound: ``q = max(r + gamma * v, G)`` with ``G`` the discounted return along
        the row's own stored trajectory to its last stored row, bootstrapped there by that row's q
        (``sb3_anq.memory.episodes.trajectory_terms``). Not given: the paper's eq. (7) alone.
    """
    # float32 halves the memory traffic of the gather that dominates each sweep; its rounding
    # (about 1e-7 of |q|) is far below any useful tolerance.
    rewards = np.asarray(rewards, dtype=np.float32)
    bootstrap = (gamma * (~np.asarray(terminated, dtype=bool))).astype(np.float32)
    neighbor_rows = np.asarray(neighbor_rows, dtype=np.int64)
    valid = neighbor_rows >= 0
    all_valid = bool(valid.all())
    gather = neighbor_rows if all_valid else np.where(valid, neighbor_rows, 0)
    inverse_count = (1.0 / np.maximum(valid.sum(axis=1), 1)).astype(np.float32)
    q = np.asarray(q_init, dtype=np.float32).copy()
    if successors is not None:
        partial, discount, end_rows = trajectory_terms(successors, rewards, gamma)
        bounded = np.flatnonzero(end_rows != np.arange(len(q)))
        partial, discount, end_rows = partial[bounded], discount[bounded], end_rows[bounded]
    max_change, n_iterations = np.inf, 0
    while n_iterations < max_iterations:
        neighbor_q = q[gather]
        if not all_valid:
            neighbor_q[~valid] = 0.0
        v = neighbor_q.sum(axis=1) * inverse_count  # eq. (6)
        q_new = rewards + bootstrap * v  # eq. (7)
        if successors is not None:
            # max of two gamma-contractions (the bound's coefficient gamma**length <= gamma): still one
            q_new[bounded] = np.maximum(q_new[bounded], partial + discount * q[end_rows])
        max_change = float(np.max(np.abs(q_new - q))) if len(q) else 0.0
        q = q_new
        n_iterations += 1
        if max_change < tolerance:
            break
    return QIterationResult(q, n_iterations, max_change, bool(max_change < tolerance))

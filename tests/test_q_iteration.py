import numpy as np
import pytest

from sb3_anq.common.q_iteration import iterate_q
from sb3_anq.memory import episode_returns


def chain(n, terminal_last=True):
    """Deterministic chain 0 -> 1 -> ... -> n-1; each row's only neighbour of s_t+1 is the next row."""
    rewards = np.ones(n)
    neighbors = np.arange(1, n + 1).reshape(n, 1)
    neighbors[-1] = -1 if terminal_last else n - 1  # the last state loops on itself when not terminal
    terminated = np.zeros(n, dtype=bool)
    terminated[-1] = terminal_last
    return rewards, terminated, neighbors


def test_chain_converges_to_analytic_returns():
    gamma, n = 0.9, 6
    rewards, terminated, neighbors = chain(n)
    result = iterate_q(rewards, terminated, neighbors, np.zeros(n), gamma, tolerance=1e-9, max_iterations=100)
    steps_left = np.arange(n, 0, -1)
    expected = (1 - gamma**steps_left) / (1 - gamma)
    np.testing.assert_allclose(result.q_values, expected, rtol=1e-6)
    assert result.converged and result.n_iterations <= n + 1


def test_truncation_bootstraps_termination_does_not():
    gamma, n = 0.5, 3
    rewards, _, neighbors = chain(n, terminal_last=False)
    # Last row truncated (not terminal): it bootstraps from itself, q = 1 / (1 - gamma) = 2.
    result = iterate_q(rewards, np.zeros(n, bool), neighbors, np.zeros(n), gamma, 1e-10, 1000)
    np.testing.assert_allclose(result.q_values, [2.0, 2.0, 2.0], rtol=1e-6)
    # Same rows, last one terminal: no bootstrap there.
    terminated = np.array([False, False, True])
    result = iterate_q(rewards, terminated, neighbors, np.zeros(n), gamma, 1e-10, 1000)
    np.testing.assert_allclose(result.q_values, [1.75, 1.5, 1.0], rtol=1e-6)


def test_mean_over_neighbours_and_missing_ones():
    # Row 0's s_t+1 has neighbours rows 1 and 2 (q fixed by termination at 0 and 10).
    rewards = np.array([0.0, 0.0, 10.0])
    terminated = np.array([False, True, True])
    neighbors = np.array([[1, 2], [-1, -1], [-1, -1]])
    result = iterate_q(rewards, terminated, neighbors, np.zeros(3), 1.0 - 1e-9, 1e-9, 100)
    np.testing.assert_allclose(result.q_values, [5.0, 0.0, 10.0], rtol=1e-6)
    # a missing neighbour is left out of the mean, not read as 0
    rewards = np.array([0.0, 4.0, 10.0])
    result = iterate_q(rewards, terminated, np.array([[1, -1], [-1, -1], [-1, -1]]), np.zeros(3), 0.5, 1e-9, 100)
    np.testing.assert_allclose(result.q_values, [2.0, 4.0, 10.0], rtol=1e-6)


def test_max_iterations_is_respected():
    rewards, terminated, neighbors = chain(50)
    result = iterate_q(rewards, terminated, neighbors, np.zeros(50), 0.99, 1e-12, max_iterations=3)
    assert result.n_iterations == 3 and not result.converged


def test_episode_returns():
    # two interleaved episodes (as rows of two envs arrive), one ends in a termination
    episode_ids = np.array([0, 1, 0, 1, 0, 1])
    episode_steps = np.array([0, 0, 1, 1, 2, 2])
    rewards = np.array([1.0, 2.0, 1.0, 2.0, 1.0, 2.0])
    terminated = np.array([False, False, False, False, True, False])
    g = episode_returns(episode_ids, episode_steps, rewards, terminated, gamma=0.5)
    np.testing.assert_allclose(g, [1.75, 3.5, 1.5, 3.0, 1.0, 2.0])


# ---------------------------------------------------------------- the trajectory lower bound


def test_trajectory_terms_match_a_loop():
    from sb3_anq.memory import trajectory_terms

    rng = np.random.default_rng(3)
    # three chains: 0->1->2->3 (end 3), 4->5 (end 5), 6 alone; then a long chain 7..106
    successors = np.array([1, 2, 3, -1, 5, -1, -1] + list(range(8, 107)) + [-1])
    rewards = rng.normal(size=len(successors))
    gamma = 0.9
    partial, discount, end = trajectory_terms(successors, rewards, gamma)
    for t in range(len(successors)):
        total, d, i = 0.0, 1.0, t
        while successors[i] >= 0:
            total += d * rewards[i]
            d *= gamma
            i = successors[i]
        assert end[t] == i
        assert partial[t] == pytest.approx(total, rel=1e-5, abs=1e-5)
        assert discount[t] == pytest.approx(d, rel=1e-5)


def test_trajectory_bound_gives_the_monte_carlo_return_where_neighbours_underestimate():
    # One terminated episode of 50 steps, reward 1 per step; every row's only "neighbour" is a row
    # with reward 0 that terminates: eq. (7) alone gives q = 1 everywhere, the bound gives the return.
    n, gamma = 50, 0.95
    rewards = np.r_[np.ones(n), 0.0]
    terminated = np.r_[np.zeros(n - 1, bool), True, True]
    neighbors = np.full((n + 1, 1), n)
    successors = np.r_[np.arange(1, n), -1, -1]
    plain = iterate_q(rewards, terminated, neighbors, np.zeros(n + 1), gamma, 1e-6, 1000)
    assert np.allclose(plain.q_values[:n], 1.0)
    bounded = iterate_q(rewards, terminated, neighbors, np.zeros(n + 1), gamma, 1e-6, 1000, successors=successors)
    expected = (1 - gamma ** (n - np.arange(n))) / (1 - gamma)
    assert np.allclose(bounded.q_values[:n], expected, atol=1e-4)
    assert bounded.converged


def test_trajectory_bound_never_lowers_q_and_bootstraps_an_unfinished_episode():
    rng = np.random.default_rng(0)
    n, k, gamma = 300, 5, 0.99
    rewards = rng.normal(size=n)
    terminated = np.zeros(n, bool)  # one long unfinished chain: the bound bootstraps at its end
    successors = np.r_[np.arange(1, n), -1]
    neighbors = rng.integers(0, n, size=(n, k))
    plain = iterate_q(rewards, terminated, neighbors, np.zeros(n), gamma, 1e-6, 5000)
    bounded = iterate_q(rewards, terminated, neighbors, np.zeros(n), gamma, 1e-6, 5000, successors=successors)
    assert bounded.converged
    assert (bounded.q_values >= plain.q_values - 1e-3).all()
    # it is the fixed point of q = max(T q, G(q))
    q = bounded.q_values.astype(np.float64)
    v = q[neighbors].mean(axis=1)
    g = np.array([sum(gamma**j * rewards[t + j] for j in range(n - 1 - t)) + gamma ** (n - 1 - t) * q[n - 1]
                  for t in range(n)])
    target = rewards + gamma * v
    target[:-1] = np.maximum(target[:-1], g[:-1])
    assert np.allclose(q, target, atol=1e-3)

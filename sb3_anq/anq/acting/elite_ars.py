"""The elite regression with a linear correction improved by Augmented Random Search (not in the paper)."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_anq.anq.acting.base import Decision, Embed, RuleDescription
from sb3_anq.anq.acting.elite import EliteRule


SIGNS = (1.0, -1.0)  # the two sides of an antithetic pair: M + nu delta and M - nu delta


class EliteARS(EliteRule):
    """
    The elite regression plus a linear correction of the state (not in the paper), improved by
    Augmented Random Search (ARS V2-t, Mania et al. 2018). The deterministic action is ``clip(sum_j
    w_j (a_j - c_j) + M z)``: :class:`EliteRule`'s weighted sum over the elite rows' stored actions
    ``a_j``, each less ``c_j``, the correction this rule added when it took that action (recorded per
    memory row as it explores, ``taken_with``; 0 for rows taken without one: the elite's episodes were
    run under the correction, and regressing their stored actions then adding ``M z`` would count it
    twice), plus a matrix ``M`` (action_dim x obs_dim, zero at first) times ``z``, the state
    standardised by the elite's statistics. A decision gives ``weighted_sum = sum_j w_j a_j`` and
    ``correction = M z - sum_j w_j c_j``.

    Each exploring episode that follows the elite runs one side of an antithetic pair, ``M + nu delta_i``
    or ``M - nu delta_i`` (``delta_i`` standard normal, ``n_directions`` of them a batch), without the
    algorithm's action noise, as ARS's rollouts are run (so that ``r_i+ - r_i-`` measures the
    perturbation, not the noise). Each is scored by its return plus ``alive_bonus_offset`` per step it
    lasted (ARS's shift: on Hopper, -1 takes away the survival bonus, which otherwise pays standing
    still for a thousand steps; the elite is still ranked by the full return). When the batch's ``2
    n_directions`` episodes have ended, their scores update ``M += alpha / (b sigma_R) sum_i (r_i+ -
    r_i-) delta_i`` over the ``b = top_directions`` directions of best ``max(r_i+, r_i-)``, ``sigma_R``
    the std of those scores. The defaults are ARS's Hopper settings; ``correction`` is ``M``.

    :param elite_neighbors: the elite rows of the regression (at least 2)
    :param n_directions: perturbations a batch (ARS's N)
    :param top_directions: the best of them used in the update (b)
    :param step_size: alpha
    :param exploration: nu, the perturbations' scale
    :param alive_bonus_offset: added to a perturbed episode's return per step it lasted, for ARS's score
        (sb3-contrib's ``ARS(alive_bonus_offset=...)``; the RL Zoo's ARS entries: -1 on Hopper and Walker2d)
    """

    def __init__(self, action_space: spaces.Box, embed: Embed, n_neighbors: int = 10, elite_neighbors: int = 16,
                 n_directions: int = 8, top_directions: int = 4, step_size: float = 0.01, exploration: float = 0.025,
                 alive_bonus_offset: float = 0.0, **elite_kwargs: Any):
        super().__init__(action_space, embed, n_neighbors, elite_neighbors=elite_neighbors, **elite_kwargs)
        if self.elite_neighbors < 2:
            raise ValueError(f"elite_ars corrects the elite's regression: elite_neighbors must be at least 2, got {elite_neighbors}.")
        if not 1 <= int(top_directions) <= int(n_directions):
            raise ValueError(f"top_directions must lie in [1, n_directions], got {top_directions} and {n_directions}.")
        for name, value in (("step_size", step_size), ("exploration", exploration)):
            if not float(value) > 0:
                raise ValueError(f"{name} must be positive, got {value}.")
        if not np.isfinite(float(alive_bonus_offset)):
            raise ValueError(f"alive_bonus_offset must be a finite number, got {alive_bonus_offset}.")
        self.alive_bonus_offset = float(alive_bonus_offset)
        self.n_directions, self.top_directions = int(n_directions), int(top_directions)
        self.step_size, self.exploration = float(step_size), float(exploration)
        self.correction: np.ndarray | None = None  # M, (action_dim, obs_dim)
        self.updates = 0  # ARS steps taken
        self.directions: np.ndarray | None = None  # the batch's delta_i, (N, action_dim, obs_dim)
        self.results = np.full((self.n_directions, 2), np.nan)  # r_i+ and r_i-
        self.pending: list[tuple[int, int]] = []  # (direction, side) not yet run
        self.running: dict[int, tuple[int, int]] = {}  # env -> (direction, side) of its current episode
        self.taken_with: np.ndarray | None = None  # c: per memory slot, the correction its action was taken with
        self._replayed: np.ndarray | None = None  # a_j - c_j of each elite row
        self._quiet: np.ndarray | None = None  # per env, after explore: does it run a side of a pair?

    def _new_batch(self) -> None:
        assert self.correction is not None and self.rng is not None
        self.directions = self.rng.standard_normal((self.n_directions, *self.correction.shape))
        self.results[:] = np.nan
        self.pending = [(i, side) for i in range(self.n_directions) for side in (0, 1)]
        self.running = {}

    def _choose_elite(self, keys: np.ndarray, rows: dict[str, np.ndarray], observations: np.ndarray) -> dict[str, float]:
        logged = super()._choose_elite(keys, rows, observations)
        if self.elite is not None and self.correction is None:
            self.correction = np.zeros((self.action_space.shape[0], self.elite.observations.shape[1]))
        if self.correction is not None and self.directions is None:  # the first batch, or the first after a load
            self._new_batch()
        if self.elite is not None:
            self._replayed = self.elite.actions - self._taken_with(self.elite.keys)
        if self.correction is not None:
            logged.update(ars_updates=self.updates, ars_correction_norm=float(np.linalg.norm(self.correction)))
        return logged

    def _taken_with(self, keys: np.ndarray) -> np.ndarray:
        """``c`` of the memory rows ``keys``: the correction this rule added to their actions (0 where none)."""
        assert self.memory is not None
        if self.taken_with is None or len(self.taken_with) != self.memory.capacity:
            return np.zeros((len(keys), self.action_space.shape[0]), dtype=np.float32)
        return self.taken_with[np.asarray(keys, dtype=np.int64) % self.memory.capacity]

    def _regression(self, observations: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, ...]:
        """
        The elite's regression over ``a_j - c_j`` plus ``gains z`` (gains: (a, d), or one per observation):
        ``(near, distances, weights, gains z, sum_j w_j (a_j - c_j) + gains z)``, the last the sum before the clip.
        """
        assert self.elite is not None and self._replayed is not None
        near, distances, weights = self.elite.regression_weights(observations, self.elite_neighbors)
        z = self.elite.standardize(observations)
        added = z @ gains.T if gains.ndim == 2 else np.einsum("nad,nd->na", gains, z)
        return near, distances, weights, added, np.einsum("nk,nka->na", weights, self._replayed[near]) + added

    def describe(self, decision: Decision | None = None) -> RuleDescription:
        words = super().describe(decision)
        if self.elite is None or self.correction is None:
            return words
        return words._replace(
            policy=(f"in each state it combines the actions taken in the {self.elite_neighbors} most similar states of its "
                    f"{self.elite.n_episodes} best stored episodes (a locally weighted regression on the state: the weighted "
                    "sum of their stored actions, each less the correction it was taken with) and adds a linear correction "
                    f"of the state, M z, that random search learnt from its exploring episodes' returns ({self.updates} "
                    "updates), clipped to the action bounds"),
            correction="(M z - sum_j weight_j c_j)",
            correction_note=("my linear correction of the state, less what the rows' actions already hold of it (z: this "
                             "state standardised by my best episodes' mean and std; M: the matrix random search has learnt "
                             "from my exploring episodes' returns; c_j: the correction I added when I took row j's action)"))

    def act(self, observations: np.ndarray) -> Decision:
        elite = self.elite
        if elite is None or self.correction is None:
            return super().act(observations)
        near, distances, weights, _, before_clip = self._regression(observations, self.correction)
        stored_sum = np.einsum("nk,nka->na", weights, elite.actions[near])
        chosen = elite.keys[near[np.arange(len(near)), weights.argmax(axis=1)]]
        return Decision(np.clip(before_clip, -1.0, 1.0).astype(np.float32), chosen, elite.keys[near],
                        (-distances).astype(np.float32), self.name, weights.astype(np.float32), stored_sum,
                        before_clip - stored_sum)

    def explore(self, observations: np.ndarray) -> np.ndarray:
        self._quiet = None
        if self.elite is None or self.correction is None:
            return super().explore(observations)
        memory = self.memory
        assert memory is not None
        following = self._followers(len(observations))
        actions = np.empty((len(observations), self.action_space.shape[0]), dtype=np.float32)
        if not following.all():
            actions[~following] = self.paper.act(observations[~following]).actions
        if self.taken_with is None or len(self.taken_with) != memory.capacity:
            self.taken_with = np.zeros((memory.capacity, self.action_space.shape[0]), dtype=np.float32)
        slots = (memory.next_key + np.arange(len(observations))) % memory.capacity  # the rows these actions make
        self.taken_with[slots] = 0.0
        envs = np.flatnonzero(following)
        if len(envs):
            gains = np.repeat(self.correction[None], len(envs), axis=0)
            for row, env in enumerate(envs):
                if env in self.running:
                    direction, side = self.running[env]
                    gains[row] += SIGNS[side] * self.exploration * self.directions[direction]  # type: ignore[index]
            *_, added, before_clip = self._regression(observations[envs], gains)
            actions[envs] = np.clip(before_clip, -1.0, 1.0).astype(np.float32)
            self.taken_with[slots[envs]] = added
        self._quiet = np.array([env in self.running and bool(following[env]) for env in range(len(observations))])
        return actions

    def without_noise(self) -> np.ndarray | None:
        """The envs running a side of a pair: ARS's rollouts are noise-free."""
        return self._quiet

    def episodes_ended(self, envs: np.ndarray, episodes: np.ndarray, returns: np.ndarray) -> None:
        """Record the score of each perturbed episode that ended (ARS's step once the batch is complete), then the elite's draw."""
        for env, episode, episode_return in zip(envs.tolist(), episodes.tolist(), returns.tolist()):
            if env in self.running:
                direction, side = self.running.pop(env)
                self.results[direction, side] = self.score(episode, episode_return)
                if not np.isnan(self.results).any():  # the batch is complete
                    self._update()
        super().episodes_ended(envs, episodes, returns)

    def _begin_episodes(self, envs: np.ndarray) -> None:
        """:class:`EliteRule`'s draw, then each elite-following episode's side of a pair, while the batch has one to run."""
        super()._begin_episodes(envs)
        if self.correction is None:
            return
        for env in envs.tolist():
            if self.following[env] and self.pending:
                self.running[env] = self.pending.pop(0)

    def score(self, episode: int, episode_return: float) -> float:
        """ARS's score of the perturbed episode ``episode``, which has ended with ``episode_return``: plus the offset per step."""
        if self.alive_bonus_offset == 0.0:
            return episode_return
        memory = self.memory
        assert memory is not None
        steps = np.count_nonzero(memory.alive & (memory.episode_ids == int(episode)))
        return episode_return + self.alive_bonus_offset * float(steps)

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

    def forget(self, keys: np.ndarray) -> None:
        if self.elite is not None and self._replayed is not None:
            self._replayed = self._replayed[~np.isin(self.elite.keys, keys)]
        super().forget(keys)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "correction": self.correction, "updates": self.updates, "taken_with": self.taken_with}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.correction, self.updates = state["correction"], int(state["updates"])
        # a model saved before c was recorded: its rows count as taken without a correction
        self.taken_with = state.get("taken_with")
        self._replayed = None if self.elite is None else self.elite.actions - self._taken_with(self.elite.keys)
        self.directions = None  # a batch interrupted by the save is dropped: the next refresh draws a new one

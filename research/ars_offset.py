"""
The arms that made ``elite_ars`` score and run its rollouts as ARS does (Mania, Guy and Recht 2018),
kept so that their recorded commands run as written (docs/research/learning-redesign.md):

- ``OffsetARS``: ``elite_ars`` whose elite regresses the stored actions themselves (the correction
  they were taken with counted twice, as ``elite_ars`` did before it replayed the base actions), with
  ``alive_bonus_offset`` on ARS's score and, with ``noise_free_pairs=True``, the pairs' episodes run
  without the exploration noise (otherwise with it).
- ``BaseReplayARS``: the arm that became ``elite_ars`` (the offset, noise-free pairs and the base
  actions replayed); it is ``elite_ars`` itself.
- ``StandFirstARS``: the offset only while the elite stands.
- ``BestCorrectionARS``: the deterministic policy acts with the best correction so far, not the last.

Used as ``policy_kwargs=dict(acting_rule='research.ars_offset.OffsetARS', acting_rule_kwargs=...)``
from the repository root.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_anq.anq.acting import Decision, EliteARS


class OffsetARS(EliteARS):
    def __init__(self, *args: Any, noise_free_pairs: bool = False, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.noise_free_pairs = bool(noise_free_pairs)

    def _taken_with(self, keys: np.ndarray) -> np.ndarray:
        return np.zeros((len(keys), self.action_space.shape[0]), dtype=np.float32)

    def without_noise(self) -> np.ndarray | None:
        return super().without_noise() if self.noise_free_pairs else None


class BaseReplayARS(EliteARS):
    def __init__(self, *args: Any, noise_free_pairs: bool = True, **kwargs: Any):
        if not noise_free_pairs:
            raise ValueError("BaseReplayARS is elite_ars, whose pairs run without noise: noise_free_pairs must be True.")
        super().__init__(*args, **kwargs)


class StandFirstARS(EliteARS):
    """
    ``elite_ars`` whose ``alive_bonus_offset`` applies to a batch only if the elite stood when the
    batch was drawn (at least half of its episodes reached the time limit: truncated, not fallen);
    otherwise the batch is scored by the full return, which learns to stand first (the research page,
    "third round").
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.offset_on = False  # does the running batch's score take the offset?

    def elite_stands(self) -> bool:
        """At least half of the elite's episodes ended at the time limit."""
        elite, memory = self.elite, self.memory
        if elite is None or memory is None:
            return False
        truncated = memory.truncated[elite.keys % memory.capacity].reshape(len(elite.keys))
        episodes, rows = np.unique(elite.episode_ids, return_inverse=True)
        survived = np.zeros(len(episodes), dtype=bool)
        np.logical_or.at(survived, rows, truncated)
        return bool(survived.mean() >= 0.5)

    def _new_batch(self) -> None:
        super()._new_batch()
        self.offset_on = self.elite_stands()

    def score(self, episode: int, episode_return: float) -> float:
        return super().score(episode, episode_return) if self.offset_on else episode_return

    def refresh(self, keys, rows, observations):
        logged = super().refresh(keys, rows, observations)
        if self.correction is not None:
            logged["ars_offset_on"] = float(self.offset_on)
        return logged


class BestCorrectionARS(EliteARS):
    """
    ``elite_ars`` whose deterministic action (``act``: evaluation, ``predict(deterministic=True)``) takes
    the correction ``M`` of the batch whose antithetic episodes had the highest mean return (the full
    return, what an evaluation measures; the later batch on a tie), not the last ``M``: the mean of a
    batch's ``2 N`` returns estimates the return of the ``M`` they perturbed, and ARS's last steps move
    ``M`` away from a policy that already solved the task as easily as towards one. Exploring runs from
    the last ``M`` as ``elite_ars`` does (the research page, "the best correction").
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.returns = np.full((self.n_directions, 2), np.nan)  # the batch's full returns (results holds its scores)
        self.best_correction: np.ndarray | None = None
        self.best_return = -np.inf

    def _new_batch(self) -> None:
        super()._new_batch()
        self.returns[:] = np.nan

    def episodes_ended(self, envs: np.ndarray, episodes: np.ndarray, returns: np.ndarray) -> None:
        for env, episode_return in zip(envs.tolist(), returns.tolist()):
            if env in self.running:
                self.returns[self.running[env]] = episode_return
        super().episodes_ended(envs, episodes, returns)

    def _update(self) -> None:
        assert self.correction is not None
        batch_return = float(self.returns.mean())
        if batch_return >= self.best_return:
            self.best_return, self.best_correction = batch_return, self.correction.copy()
        super()._update()

    def act(self, observations: np.ndarray) -> Decision:
        if self.best_correction is None or self.correction is None:
            return super().act(observations)
        last, self.correction = self.correction, self.best_correction
        try:
            return super().act(observations)
        finally:
            self.correction = last

    def refresh(self, keys, rows, observations):
        logged = super().refresh(keys, rows, observations)
        if self.best_correction is not None:
            logged["ars_best_batch_return"] = self.best_return
        return logged

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "best_correction": self.best_correction, "best_return": self.best_return}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.best_correction, self.best_return = state["best_correction"], float(state["best_return"])

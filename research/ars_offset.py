"""
ARS scored and run as ARS scores and runs it (Mania, Guy and Recht 2018), on the elite_ars rule:

- ``alive_bonus_offset``: each perturbed episode is scored by its return plus this much per step it
  lasted (ARS's ``shift``, sb3-contrib's ``ARS(alive_bonus_offset=...)``; -1 on Hopper removes the
  survival bonus, -0.5 halves it). The elite is still ranked by the full return.
- ``noise_free_pairs``: the episodes of an antithetic pair act without the algorithm's exploration
  noise (ARS's rollouts are noise-free), so ``r+ - r-`` measures the perturbation, not the noise.

Used as ``policy_kwargs=dict(acting_rule='research.ars_offset.OffsetARS', acting_rule_kwargs=...)``
from the repository root.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_anq.anq.acting import EliteARS


class OffsetARS(EliteARS):
    def __init__(self, *args: Any, alive_bonus_offset: float = 0.0, noise_free_pairs: bool = False, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.alive_bonus_offset, self.noise_free_pairs = float(alive_bonus_offset), bool(noise_free_pairs)
        self._quiet: np.ndarray | None = None

    def score(self, episode: int, episode_return: float) -> float:
        memory = self.memory
        assert memory is not None
        steps = np.count_nonzero(memory.alive & (memory.episode_ids == int(episode)))
        return episode_return + self.alive_bonus_offset * float(steps)

    def explore(self, observations: np.ndarray) -> np.ndarray:
        actions = super().explore(observations)
        self._quiet = None
        if self.noise_free_pairs and self.correction is not None:
            self._quiet = np.array([env in self.running and bool(self.following[env]) for env in range(len(observations))])
        return actions

    def without_noise(self) -> np.ndarray | None:
        return self._quiet


class BaseReplayARS(OffsetARS):
    """
    :class:`OffsetARS` whose elite replays the actions its episodes took *without* the correction
    they took them with. The elite's episodes were run under ``M + nu delta`` (or ``M``), so their
    stored actions already hold that correction; the regression reproduces them, and adding ``M z``
    on top counts the correction twice (on Hopper, seed 11 at 300k: ``|M z|`` averages 0.12 against
    actions of 0.40, the elite's episodes return 1646-2476, the deterministic policy 1076). Here the
    rule records, for every row it explores, the correction it added (``applied``, by memory slot),
    and the elite regresses ``stored action - applied correction``: the action is ``clip(sum_j w_j
    b_j + M z)`` with ``b_j`` the base actions.
    """

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.applied: np.ndarray | None = None  # (capacity, action_dim): the correction in each slot's action
        self._last_correction: np.ndarray | None = None

    def _correct(self, decision, observations, gains):
        corrected = super()._correct(decision, observations, gains)
        self._last_correction = corrected.correction
        return corrected

    def explore(self, observations: np.ndarray) -> np.ndarray:
        memory = self.memory
        assert memory is not None
        if self.applied is None or len(self.applied) != memory.capacity:
            self.applied = np.zeros((memory.capacity, self.action_space.shape[0]), dtype=np.float32)
        self._last_correction = None
        actions = super().explore(observations)
        slots = (memory.next_key + np.arange(len(observations))) % memory.capacity  # the rows these actions make
        self.applied[slots] = 0.0
        if self._last_correction is not None:  # the elite-following envs, in order
            self.applied[slots[np.flatnonzero(self.following[: len(observations)])]] = self._last_correction
        return actions

    def refresh(self, keys, rows, observations):
        logged = super().refresh(keys, rows, observations)
        if self.elite is not None and self.applied is not None:
            self.elite.actions = self.elite.actions - self.applied[self.elite.keys % len(self.applied)]
        return logged

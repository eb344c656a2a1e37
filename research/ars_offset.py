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

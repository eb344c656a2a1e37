"""The exploration noise of eq. (10) as SB3 ``ActionNoise`` objects, drawn from their own numpy ``Generator``."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise, VectorizedActionNoise

#: The paper's noise (sigma of eq. 10, in scaled action units [-1, 1]; the paper does not state it).
DEFAULT_SIGMA = 0.1


class GaussianActionNoise(NormalActionNoise):
    """
    The exploration noise N(mean, sigma) of eq. (10), in scaled action units ([-1, 1], what ANQ
    stores), drawn from a numpy ``Generator`` rather than numpy's global state, so that ANQ never
    touches the user's random state. Copies (SB3 makes one per env) share the generator: each env
    draws its own noise from one stream.

    :param mean: per-dimension mean mu
    :param sigma: per-dimension standard deviation (>= 0)
    :param rng: the generator; None: ANQ gives the noise its own noise stream (seeded by its ``seed``)
    """

    def __init__(self, mean: np.ndarray, sigma: np.ndarray, rng: np.random.Generator | None = None):
        sigma = np.asarray(sigma)
        if not np.all(sigma >= 0):
            raise ValueError(f"action_noise: sigma (the exploration noise's standard deviation) must be >= 0, got {sigma}.")
        super().__init__(np.asarray(mean, dtype=np.float32), sigma.astype(np.float32))
        self.rng = rng

    def __call__(self) -> np.ndarray:
        return self.rng.normal(self._mu, self._sigma).astype(self._dtype)  # type: ignore[union-attr]

    @property
    def sigma(self) -> np.ndarray:
        """The current standard deviation (a copy)."""
        return self._sigma.copy()

    def with_generator(self, rng: np.random.Generator) -> GaussianActionNoise:
        """A copy of this noise that draws from ``rng``."""
        twin = self.__deepcopy__({})
        twin.rng = rng
        return twin

    def __deepcopy__(self, memo: dict) -> GaussianActionNoise:
        twin = object.__new__(type(self))
        twin.__dict__.update({name: np.copy(value) if isinstance(value, np.ndarray) else value
                              for name, value in self.__dict__.items()})
        return twin

    def __repr__(self) -> str:
        return f"{type(self).__name__}(mu={self._mu}, sigma={self._sigma})"


class DecayingGaussianActionNoise(GaussianActionNoise):
    """
    :class:`GaussianActionNoise` whose sigma falls linearly from ``sigma`` to ``final_sigma`` over
    the ``learn()`` budget (not in the paper). ANQ calls :meth:`set_progress` at each learning phase
    with SB3's progress remaining (1 at the start of the budget, 0 at its end).

    :param final_sigma: sigma at the end of the budget (>= 0)
    """

    def __init__(self, mean: np.ndarray, sigma: np.ndarray, final_sigma: float | np.ndarray = 0.0,
                 rng: np.random.Generator | None = None):
        super().__init__(mean, sigma, rng)
        final = np.asarray(final_sigma, dtype=np.float64)
        if not np.all(final >= 0):
            raise ValueError(f"action_noise: final_sigma must be >= 0, got {final_sigma}.")
        # float64, as given: sigma at each phase is computed from these, then stored as float32
        self.initial_sigma = np.asarray(sigma, dtype=np.float64).copy()
        self.final_sigma = final

    def set_progress(self, progress_remaining: float) -> None:
        """sigma = final_sigma + (sigma - final_sigma) * progress_remaining (1: start of the budget, 0: its end)."""
        self._sigma[:] = self.final_sigma + (self.initial_sigma - self.final_sigma) * progress_remaining

    def __repr__(self) -> str:
        return f"{type(self).__name__}(mu={self._mu}, sigma={self._sigma}, final_sigma={self.final_sigma})"


def gaussian_noise(action_dim: int, sigma: float = DEFAULT_SIGMA, final_sigma: float | None = None,
                   mean: float = 0.0, rng: np.random.Generator | None = None) -> GaussianActionNoise:
    """The same sigma in every dimension: constant (``final_sigma=None``) or decaying to ``final_sigma``."""
    mu, scale = np.full(action_dim, mean), np.full(action_dim, sigma)
    if final_sigma is None:
        return GaussianActionNoise(mu, scale, rng)
    return DecayingGaussianActionNoise(mu, scale, final_sigma, rng)


def with_noise_stream(noise: ActionNoise | None, action_dim: int, rng: np.random.Generator) -> ActionNoise:
    """ANQ's noise: the paper's N(0, 0.1) from ``rng`` when none is given; a Gaussian one without a generator draws from ``rng``."""
    if noise is None:
        return gaussian_noise(action_dim, rng=rng)
    if isinstance(noise, GaussianActionNoise) and noise.rng is None:
        return noise.with_generator(rng)
    return noise


def step_noise_schedule(noise: ActionNoise | None, progress_remaining: float) -> float | None:
    """Set the progress of a noise with a schedule (``set_progress``; each env's copy): its mean sigma, or None."""
    noises = noise.noises if isinstance(noise, VectorizedActionNoise) else [noise]
    scheduled = [each for each in noises if hasattr(each, "set_progress")]
    for each in scheduled:
        each.set_progress(progress_remaining)
    return float(np.mean(scheduled[0].sigma)) if scheduled and hasattr(scheduled[0], "sigma") else None

"""Does the explanation give the action the agent takes? Measured on live rollouts."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

if TYPE_CHECKING:
    from sb3_anq.anq.anq import ANQ


@dataclass(frozen=True)
class FidelityResult:
    """``agreement``: share of checked steps where ``explain(obs).action == predict(obs, deterministic=True)``."""

    agreement: float
    n_checked: int  #: observations with evidence (checked)
    n_random: int  #: observations without evidence (random action: cannot agree, not counted)
    max_abs_difference: float  #: largest ``abs(explained - predicted)`` over the checked steps

    def __float__(self) -> float:
        return self.agreement


def fidelity(model: ANQ, env: VecEnv | gym.Env | str, n_steps: int = 1_000, seed: int | None = None) -> FidelityResult:
    """
    Roll the deterministic policy out in ``env`` for ``n_steps`` steps (per env) and, at every
    step, compare ``model.explain(obs).action`` with ``model.predict(obs, deterministic=True)``.

    :param env: a VecEnv (its observations are what ``predict`` takes, e.g. through VecNormalize),
        a gymnasium env or an env id
    """
    if not model.memory.is_indexed:
        raise ValueError("fidelity is undefined before the first learning phase: there is no index, every action is random.")
    if n_steps < 1:
        raise ValueError(f"n_steps must be at least 1, got {n_steps}.")
    vec_env = _as_vec_env(env, seed)
    obs = vec_env.reset()
    agree = checked = random = 0
    max_diff = 0.0
    for _ in range(int(n_steps)):
        predicted, _ = model.predict(obs, deterministic=True)
        explained = model.explain(obs)
        for i, explanation in enumerate(explained):
            if explanation.random:
                random += 1
                continue
            checked += 1
            agree += bool(np.array_equal(explanation.action, predicted[i]))
            max_diff = max(max_diff, float(np.max(np.abs(explanation.action - predicted[i]))))
        obs, _, _, _ = vec_env.step(predicted)
    return FidelityResult(agree / checked if checked else float("nan"), checked, random, max_diff)


def _as_vec_env(env: Any, seed: int | None) -> VecEnv:
    if isinstance(env, VecEnv):
        if seed is not None:
            env.seed(seed)
        return env
    if isinstance(env, str):
        return make_vec_env(env, n_envs=1, seed=seed)
    if isinstance(env, gym.Env):
        vec_env = DummyVecEnv([lambda: env])
        if seed is not None:
            vec_env.seed(seed)
        return vec_env
    raise TypeError(f"fidelity takes a VecEnv, a gymnasium env or an env id, got {type(env).__name__}.")

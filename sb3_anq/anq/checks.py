"""Checks that an env's spaces and a policy name are ones ANQ can take, with what to do instead."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space


def check_policy(policy: Any, aliases: dict[str, Any]) -> None:
    """Raise a ``ValueError`` for a policy name ANQ does not have (SB3's ``MultiInputPolicy``, ``CnnPolicy``, ...)."""
    if isinstance(policy, str) and policy not in aliases:
        raise ValueError(
            f"ANQ has no policy {policy!r}: its one policy is 'MlpPolicy' (ANQPolicy), whose Sim-Encoder is an MLP "
            "over a flat Box observation. For Dict observations wrap the env with "
            "gymnasium.wrappers.FlattenObservation; for images use a state-vector observation or a wrapper that "
            "turns images into features; then pass 'MlpPolicy'."
        )


def check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise a ``ValueError`` that names the space ANQ cannot take, and what to do instead."""
    if not isinstance(action_space, spaces.Box):
        raise ValueError(
            f"ANQ acts in continuous action spaces only: it needs a gymnasium.spaces.Box action space, got "
            f"{action_space}. For Discrete, MultiDiscrete or MultiBinary actions use an algorithm made for them "
            "(e.g. DQN or PPO); combine a Dict or Tuple of continuous actions into one Box with an "
            "action wrapper around the env."
        )
    if not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
        raise ValueError(
            f"ANQ stores actions scaled to [-1, 1] and needs finite action bounds, got {action_space}. "
            "Give the env's action space finite bounds (e.g. gymnasium.wrappers.RescaleAction)."
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"ANQ's Sim-Encoder takes a flat Box observation space, got {observation_space}. "
            "Wrap Dict/Tuple observations with gymnasium.wrappers.FlattenObservation and one-hot encode Discrete ones."
        )
    if is_image_space(observation_space, check_channels=False):
        raise ValueError(
            f"ANQ's Sim-Encoder is an MLP and does not take image observations ({observation_space}). "
            "Use a state-vector observation or a wrapper that turns images into features."
        )



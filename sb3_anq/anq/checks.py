"""Checks of what ANQ is given (its arguments, the env's spaces, a policy name), each error saying what to do."""

from __future__ import annotations

import warnings
from typing import Any, Protocol

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import TrainFreq
from stable_baselines3.common.vec_env import VecEnv

from sb3_anq.common.q_iteration import LOWER_BOUNDS


class Settings(Protocol):
    """What the checks read of the algorithm (``ANQ``, which imports this module): its arguments and where learning stands."""

    batch_size: int
    buffer_size: int
    gamma: float
    action_noise: ActionNoise | None
    q_tolerance: float
    max_q_iterations: int
    gradient_steps: int
    q_lower_bound: str
    learning_starts: int
    train_freq: TrainFreq | int | tuple[int, str]
    env: VecEnv | None
    num_timesteps: int
    _steps_since_learning: int

    @property
    def n_neighbors(self) -> int: ...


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


def check_hyperparameters(model: Settings) -> None:
    """Raise a ``ValueError`` naming the first of ANQ's arguments whose value it cannot take."""
    freq = model.train_freq.frequency if isinstance(model.train_freq, TrainFreq) else model.train_freq
    freq = freq[0] if isinstance(freq, tuple) else freq
    checks = [
        (int(model.n_neighbors) >= 1, f"n_neighbors must be at least 1, got {model.n_neighbors}."),
        (int(model.batch_size) >= 1, f"batch_size must be at least 1, got {model.batch_size}."),
        (int(model.buffer_size) >= int(model.batch_size), f"buffer_size ({model.buffer_size}) must be at least batch_size ({model.batch_size})."),
        (int(model.n_neighbors) <= int(model.buffer_size),
         f"n_neighbors ({model.n_neighbors}) cannot exceed the memory size buffer_size ({model.buffer_size})."),
        (0.0 <= float(model.gamma) < 1.0, f"gamma must lie in [0, 1), got {model.gamma}."),
        (model.action_noise is None or isinstance(model.action_noise, ActionNoise),
         f"action_noise must be an SB3 ActionNoise or None (the paper's Gaussian noise), got {model.action_noise!r}."),
        (float(model.q_tolerance) > 0.0, f"q_tolerance must be > 0, got {model.q_tolerance}."),
        (int(model.max_q_iterations) >= 1, f"max_q_iterations must be at least 1, got {model.max_q_iterations}."),
        (int(model.gradient_steps) >= 0, f"gradient_steps must be >= 0, got {model.gradient_steps}."),
        (model.q_lower_bound in LOWER_BOUNDS, f"q_lower_bound must be one of {LOWER_BOUNDS}, got {model.q_lower_bound!r}."),
        (int(model.learning_starts) >= 0, f"learning_starts must be >= 0, got {model.learning_starts}."),
        (int(freq) >= 1, f"train_freq must be at least 1, got {freq}."),
    ]
    for passed, message in checks:
        if not passed:
            raise ValueError(message)


def warn_if_no_phase_can_run(model: Settings, total_timesteps: int) -> None:
    """A budget that ends before the first learning phase leaves a policy that acts at random: say so."""
    n_envs = model.env.num_envs  # type: ignore[union-attr]
    per_env = -(-(total_timesteps - model.num_timesteps) // n_envs)
    until_phase = model.train_freq.frequency - model._steps_since_learning  # type: ignore[union-attr]
    first = max(until_phase, (model.learning_starts - model.num_timesteps) // n_envs + 1)
    if per_env < first:
        warnings.warn(
            f"learn() will run no learning phase: the budget ends at {total_timesteps} env steps, but the first "
            f"phase comes after {model.num_timesteps + first * n_envs} (train_freq={model.train_freq.frequency} "  # type: ignore[union-attr]
            f"steps per env, learning_starts={model.learning_starts}). Until a phase has run every action is "
            "uniformly random, also with deterministic=True. Raise the budget or lower train_freq.",
            stacklevel=3,
        )


def check_optimizer_state(policy: Any, path: Any) -> None:
    """
    A ``ValueError`` naming ``path`` where the optimiser's saved state (``policy.optimizer.pth``) is
    not of the Sim-Encoder's weights: torch's ``load_state_dict`` checks the number of weights only,
    so another model's state of as many weights loads, and ``learn`` fails on tensor sizes later.
    """
    for group in policy.optimizer.param_groups:
        for parameter in group["params"]:
            for name, value in policy.optimizer.state.get(parameter, {}).items():
                shape = getattr(value, "shape", None)
                if shape is not None and len(shape) and tuple(shape) != tuple(parameter.shape):
                    raise ValueError(
                        f"cannot load {path}: its optimiser state (policy.optimizer.pth) holds a {name} of shape "
                        f"{tuple(shape)} for a weight of shape {tuple(parameter.shape)}: it is another model's "
                        "(its Sim-Encoder of other widths). Use the file as ANQ.save wrote it."
                    )

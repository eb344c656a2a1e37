"""One episode of the deterministic policy, acted from ``explain``: what the report and the viewer show."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from sb3_anq.common.sim_state import is_mujoco
from sb3_anq.explain.explanation import Explanation
from sb3_anq.explain.wording import episode_terms

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_anq.anq.anq import ANQ


def _sim_state_of(env: gym.Env) -> np.ndarray | None:
    unwrapped = env.unwrapped
    if not is_mujoco(unwrapped):
        return None
    return np.concatenate((unwrapped.data.qpos, unwrapped.data.qvel))


@dataclass(frozen=True)
class Episode:
    """One episode of the deterministic policy, acted from ``explain`` (its action is ``predict``'s)."""

    env_id: str
    explanations: list[Explanation]
    observations: list[np.ndarray]  #: as the env returned them (before any VecNormalize)
    sim_states: list[np.ndarray | None]  #: MuJoCo concat(qpos, qvel) before each step, None elsewhere
    rewards: list[float]

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))


def run_episode(
    model: ANQ,
    env: str | gym.Env,
    vec_normalize: VecNormalize | None = None,
    max_steps: int = 1_000,
    seed: int | None = 0,
    env_kwargs: dict[str, Any] | None = None,
    env_wrapper: Callable[[gym.Env], gym.Env] | None = None,
) -> Episode:
    """Run one episode (at most ``max_steps``) of the deterministic policy; the arguments as :func:`write_report`'s."""
    if max_steps < 1:
        raise ValueError(f"max_steps must be at least 1, got {max_steps}.")
    if not model.memory.is_indexed:
        raise ValueError("this model has no index yet (no learning phase has run): its actions are random and there is no evidence to show.")
    env_id = env if isinstance(env, str) else (env.spec.id if env.spec is not None else type(env.unwrapped).__name__)
    live_env = gym.make(env, **(env_kwargs or {})) if isinstance(env, str) else env
    if env_wrapper is not None and isinstance(env, str):
        live_env = env_wrapper(live_env)
    if live_env.observation_space.shape != model.observation_space.shape:
        raise ValueError(
            f"the env's observations {live_env.observation_space.shape} do not fit the model's {model.observation_space.shape}: "
            "make the env the way the model was trained (wrappers, env kwargs)."
        )
    obs, _ = live_env.reset(seed=seed)
    explanations: list[Explanation] = []
    observations, states, rewards = [], [], []
    for _ in range(max_steps):
        states.append(_sim_state_of(live_env))
        observations.append(np.asarray(obs, dtype=np.float32))
        policy_obs = vec_normalize.normalize_obs(obs) if vec_normalize is not None else obs
        explanation = model.explain(policy_obs)
        explanations.append(explanation)
        obs, reward, terminated, truncated, _ = live_env.step(explanation.action)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    if isinstance(env, str):
        live_env.close()
    return Episode(env_id, explanations, observations, states, rewards)


def episode_facts(model: ANQ, episode: Episode, vec_normalize: VecNormalize | None) -> dict[str, Any]:
    """The table at the top of a report: the env, the episode, the memory, the rule (in its own words)."""
    explanations = episode.explanations
    terms = episode_terms(explanations, model.policy.acting_rule)
    used = sorted({e.n_neighbors for e in explanations if not e.random})
    facts: dict[str, Any] = {
        "env": episode.env_id,
        "episode length": len(explanations),
        "episode return": f"{episode.episode_return:.2f}",
        "random actions (no evidence)": sum(e.random for e in explanations),
        "rows in memory": len(model.memory),
        "rows used per choice": (f"{', '.join(map(str, used)) or '-'} (retrieved by {terms.nearness}"
                                 + (", combined by weight)" if terms.combines else ")")),
        "how actions are chosen": terms.words.policy,
        **dict(terms.words.facts),
        "trained for": f"{model.num_timesteps} env steps",
        "simulator states kept": "yes" if model.memory.sim_state_dim else "no",
        "VecNormalize": "yes" if vec_normalize is not None else "no",
    }
    return facts

"""
The line a zoo training run of ANQ ends with: did it learn?

After ``python -m rl_zoo3.train --algo anq ...`` has trained (and before it saves), the agent is
evaluated on ``--eval-episodes`` episodes (the zoo's option, 5 by default; 0 skips this) of a fresh
evaluation env, deterministic as the zoo's own evaluations are (except on Atari and MiniGrid), and one line
gives the mean return beside what a return means on that task: a uniformly random policy's over as
many episodes, gymnasium's ``reward_threshold`` (the return at which gymnasium counts the task
solved) and the episode's step limit. A run whose policy never learnt, or whose last steps no
learning phase used, says so on that line: its return is then not what the budget's steps can teach.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np


def task_reference(env_id: str) -> str:
    """What a good return is on ``env_id``, from its gymnasium registration."""
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        return "no gymnasium registration to compare with"
    parts = []
    if spec.reward_threshold is not None:
        parts.append(f"gymnasium counts {env_id} solved at {spec.reward_threshold:g}")
    else:
        parts.append("gymnasium sets no solved return for this task")
    if spec.max_episode_steps is not None:
        parts.append(f"an episode lasts at most {spec.max_episode_steps} steps")
    return "; ".join(parts)


class RandomPolicy:
    """Uniformly random actions, with ``predict``'s signature (for ``evaluate_policy``)."""

    def __init__(self, action_space: gym.spaces.Space, seed: int | None = None):
        self.action_space = action_space
        self.action_space.seed(seed)

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, None]:
        return np.stack([self.action_space.sample() for _ in range(len(observation))]), None


def learning_note(n_phases: int, steps_after_last_phase: int, train_freq: int, n_envs: int, indexed: bool = False) -> str:
    """
    What the run's learning phases covered: none (a random agent, or with ``indexed`` the memory the
    run was loaded with), all its steps, or all but the last ones.
    """
    if n_phases == 0 and indexed:  # -i model.zip with a budget shorter than train_freq
        return (f"; no learning phase ran in this run (the first comes after train_freq={train_freq:,} steps per env): "
                "the agent acts from the memory it was loaded with")
    if n_phases == 0:
        return (f"; NO learning phase ran (the first comes after train_freq={train_freq:,} steps per env), "
                "so the agent acted uniformly at random: raise -n or lower train_freq")
    phases = f"{n_phases} learning phase{'s' if n_phases > 1 else ''}"
    if steps_after_last_phase == 0:
        return f"; {phases}, the last at the budget's last step"
    return (f"; {phases}, but the last {steps_after_last_phase * n_envs:,} steps came after the last one "
            f"(train_freq={train_freq:,} per env) and no phase learnt from them")


def verdict(env_id: str, n_timesteps: int, seconds: float, returns: np.ndarray, random_returns: np.ndarray,
            deterministic: bool, learning: str = "") -> str:
    """The one line: steps, speed, the mean return over the evaluation episodes, and what it means on the task."""
    mode = "deterministic" if deterministic else "stochastic"
    return (f"ANQ on {env_id} after {n_timesteps:,} steps ({seconds:.0f} s, {n_timesteps / max(seconds, 1e-9):.0f} steps/s): "
            f"mean return {np.mean(returns):.1f} +- {np.std(returns):.1f} over {len(returns)} {mode} episodes "
            f"(a random policy: {np.mean(random_returns):.1f}; {task_reference(env_id)}){learning}")


def learn_with_verdict(manager: Any, model: Any, original_learn: Any) -> None:
    """The zoo's ``learn``, then the evaluation and its line (skipped with ``--eval-episodes 0``)."""
    phases_before = model._n_learning_phases  # a resumed run counts only its own phases
    start = time.perf_counter()
    original_learn(manager, model)
    seconds = time.perf_counter() - start
    if manager.n_eval_episodes <= 0:
        return
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import sync_envs_normalization

    print(f"Evaluating the trained agent on {manager.n_eval_episodes} episodes (--eval-episodes; 0 skips this)")
    eval_env = manager.create_envs(manager.n_eval_envs, eval_env=True, no_log=True)
    try:
        if model.get_vec_normalize_env() is not None:
            sync_envs_normalization(model.get_env(), eval_env)  # the training statistics, as EvalCallback does
        returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=manager.n_eval_episodes,
                                     deterministic=manager.deterministic_eval, return_episode_rewards=True)
        random_returns, _ = evaluate_policy(RandomPolicy(eval_env.action_space, manager.seed), eval_env,  # type: ignore[arg-type]
                                            n_eval_episodes=manager.n_eval_episodes, return_episode_rewards=True)
    except KeyboardInterrupt:  # the zoo saves the model after an interrupt: let it
        print("Evaluation interrupted")
        return
    finally:
        eval_env.close()
    learning = learning_note(model._n_learning_phases - phases_before, model._steps_since_learning,
                             model.train_freq.frequency, model.env.num_envs, model.replay_buffer.is_indexed)
    print(verdict(manager.env_name.gym_id, int(model.num_timesteps), seconds, np.asarray(returns),
                  np.asarray(random_returns), manager.deterministic_eval, learning))

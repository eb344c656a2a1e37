"""
The ANQ search space for Optuna: ``python -m rl_zoo3.train --algo anq -optimize`` uses it through
the zoo's ``HYPERPARAMS_SAMPLER`` / ``HYPERPARAMS_CONVERTER``; plain Optuna code can call
:func:`sample_anq_params` directly (see ``examples/tune_anq_optuna.py``).
"""

from __future__ import annotations

from typing import Any

import optuna

#: Learning phases every ``train_freq`` steps: at least this many per trial, so that a trial
#: evaluates a policy that has learned more than once.
MIN_LEARNING_PHASES = 4
#: ``train_freq`` range (env steps); the top is the paper's 40,000.
TRAIN_FREQ_RANGE = (500, 40_000)


def sample_anq_params(
    trial: optuna.Trial,
    n_actions: int = 1,
    n_envs: int = 1,
    additional_args: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """
    Sample ANQ hyperparameters (the zoo's sampler signature; only ``trial`` is used).

    The budget of the trial, ``trial.user_attrs["n_timesteps"]`` (set by the zoo registration, or by
    your own objective), caps ``train_freq`` at ``n_timesteps / MIN_LEARNING_PHASES``.
    """
    low, high = TRAIN_FREQ_RANGE
    budget = trial.user_attrs.get("n_timesteps")
    if budget is not None:
        high = max(low, min(high, int(budget) // (MIN_LEARNING_PHASES * max(1, n_envs))))
    n_neighbors = trial.suggest_int("n_neighbors", 1, 32, log=True)
    params = {
        "n_neighbors": n_neighbors,
        "noise_std": trial.suggest_float("noise_std", 0.01, 0.5, log=True),  # sigma of eq. (10)
        "embedding_dim": trial.suggest_categorical("embedding_dim", [16, 32, 64, 128]),
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 3e-3, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 0.1, log=True),
        "train_freq": trial.suggest_int("train_freq", low, high, log=True),
        "q_tolerance": trial.suggest_float("q_tolerance", 1e-3, 0.1, log=True),
        # HNSW efSearch; at least n_neighbors (a search keeps only efSearch candidates)
        "ef_search": trial.suggest_int("ef_search", max(4, n_neighbors), 64, log=True),
    }
    trial.set_user_attr("gamma", 1.0 - params["one_minus_gamma"])
    return convert_anq_params(params, n_actions)


def convert_anq_params(sampled_params: dict[str, Any], n_actions: int | None = None) -> dict[str, Any]:
    """
    Turn the sampled values (``trial.params``) into ANQ constructor arguments. ``noise_std`` becomes
    ANQ's Gaussian ``action_noise`` given ``n_actions``; without it (the zoo's ``--trial-id``) it stays
    a zoo key, which the zoo registration turns into that noise.
    """
    hyperparams = dict(sampled_params)
    if "one_minus_gamma" in hyperparams:
        hyperparams["gamma"] = 1.0 - float(hyperparams.pop("one_minus_gamma"))
    if "embedding_dim" in hyperparams:
        policy_kwargs = dict(hyperparams.get("policy_kwargs") or {})
        policy_kwargs["embedding_dim"] = int(hyperparams.pop("embedding_dim"))
        hyperparams["policy_kwargs"] = policy_kwargs
    for name in ("n_neighbors", "train_freq"):
        if name in hyperparams:
            hyperparams[name] = int(hyperparams[name])
    if "ef_search" in hyperparams:  # a memory setting
        hyperparams["replay_buffer_kwargs"] = {**(hyperparams.get("replay_buffer_kwargs") or {}),
                                               "ef_search": int(hyperparams.pop("ef_search"))}
    if n_actions is not None and "noise_std" in hyperparams:
        from sb3_anq.common.noise import gaussian_noise

        hyperparams["action_noise"] = gaussian_noise(int(n_actions), float(hyperparams.pop("noise_std")))
    return hyperparams

"""Tune ANQ with Optuna directly, without the RL Zoo: the same search space as `-optimize`.

    python examples/tune_anq_optuna.py                                   # Pendulum-v1, 8 trials of 20k steps
    python examples/tune_anq_optuna.py --n-trials 2 --n-timesteps 4000   # a quick look
    # several processes sharing one study (start as many as you like, same command):
    python examples/tune_anq_optuna.py --storage logs/optuna/anq.log --study-name anq-pendulum

Each trial trains on its own env, evaluates the policy every quarter of the budget and reports the
mean return to Optuna, so that the median pruner can stop hopeless trials early.
"""

import argparse
import pathlib

import optuna
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_anq import ANQ
from sb3_anq.zoo.hyperparams_opt import sample_anq_params

parser = argparse.ArgumentParser()
parser.add_argument("--env", default="Pendulum-v1")
parser.add_argument("--n-trials", type=int, default=8)
parser.add_argument("--n-timesteps", type=int, default=20_000)
parser.add_argument("--n-evaluations", type=int, default=4)
parser.add_argument("--eval-episodes", type=int, default=5)
parser.add_argument("--storage", default=None, help="a journal file (*.log) or a database URL")
parser.add_argument("--study-name", default=None)
parser.add_argument("--seed", type=int, default=None)
args = parser.parse_args()


def objective(trial: optuna.Trial) -> float:
    trial.set_user_attr("n_timesteps", args.n_timesteps)  # caps train_freq at a quarter of the budget
    env = make_vec_env(args.env, n_envs=1)
    params = sample_anq_params(trial, n_actions=env.action_space.shape[0])  # noise_std: an action noise that wide
    eval_env = make_vec_env(args.env, n_envs=1)
    # Fixed, small-scale settings; the sampled ones (n_neighbors, noise_std, ...) come on top.
    model = ANQ("MlpPolicy", env, buffer_size=100_000, gradient_steps=50, **params)
    mean_return = float("-inf")
    steps_per_evaluation = args.n_timesteps // args.n_evaluations
    for evaluation in range(1, args.n_evaluations + 1):
        model.learn(steps_per_evaluation, reset_num_timesteps=evaluation == 1)
        mean_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
        trial.report(mean_return, step=model.num_timesteps)
        if trial.should_prune():
            raise optuna.TrialPruned()
    return mean_return


storage = args.storage
if storage is not None and storage.endswith(".log"):
    pathlib.Path(storage).parent.mkdir(parents=True, exist_ok=True)
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
study = optuna.create_study(
    study_name=args.study_name,
    storage=storage,
    load_if_exists=True,
    direction="maximize",
    sampler=optuna.samplers.TPESampler(n_startup_trials=5, seed=args.seed, multivariate=True),
    pruner=optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=args.n_evaluations // 3),
)
study.optimize(objective, n_trials=args.n_trials)

best = study.best_trial
print(f"best mean return {best.value:.1f} (trial {best.number}) with {best.params}")

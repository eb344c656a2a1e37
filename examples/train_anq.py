"""Train ANQ with model.learn() in plain user code, evaluate it, save it, load it back.

    python examples/train_anq.py                      # InvertedPendulum-v4, 30k steps, about a minute
    python examples/train_anq.py --env Pendulum-v1 --n-timesteps 50000
"""

import argparse

from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_anq import ANQ

parser = argparse.ArgumentParser()
parser.add_argument("--env", default="InvertedPendulum-v4")
parser.add_argument("--n-timesteps", type=int, default=30_000)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--save-path", default="logs/examples/anq_model.zip")
args = parser.parse_args()

env = make_vec_env(args.env, n_envs=1, seed=args.seed)
# A small-scale setting: a learning phase every 2,000 steps instead of the paper's 40,000.
model = ANQ("MlpPolicy", env, buffer_size=100_000, train_freq=2_000, gradient_steps=50, seed=args.seed, verbose=1)
model.learn(args.n_timesteps, progress_bar=False)

mean_return, std_return = evaluate_policy(model, env, n_eval_episodes=10, deterministic=True)
print(f"{args.env}: mean return {mean_return:.1f} +- {std_return:.1f} over 10 deterministic episodes "
      f"after {model.num_timesteps} steps; memory holds {len(model.memory)} rows")

model.save(args.save_path)
loaded = ANQ.load(args.save_path, env=env)
obs = env.reset()
assert (loaded.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]).all()
print(f"saved to {args.save_path} (encoder and memory in one file) and loaded back: same actions")

"""Load an agent trained with the RL Zoo, play it, and look at the memory it acts from.

    python -m rl_zoo3.train --algo anq --env InvertedPendulum-v4 -n 20000      # writes logs/anq/...
    python examples/load_zoo_agent.py --env InvertedPendulum-v4                  # the latest run
    python examples/load_zoo_agent.py --env InvertedPendulum-v4 --exp-id 2 --load-best

The zoo saves the model zip (encoder AND memory), `<env>/config.yml` with the hyperparameters, and
`<env>/vecnormalize.pkl` when it normalised observations: the agent must see observations the way
it was trained, so the same VecNormalize statistics are loaded here (frozen).
"""

import argparse
import pathlib

import yaml
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize

from sb3_anq import ANQ

parser = argparse.ArgumentParser()
parser.add_argument("--env", default="InvertedPendulum-v4")
parser.add_argument("-f", "--folder", default="logs", help="the zoo's log folder (-f of rl_zoo3.train)")
parser.add_argument("--exp-id", type=int, default=0, help="run number (0: the latest)")
parser.add_argument("--load-best", action="store_true", help="best_model.zip of the evaluations instead of the final model")
parser.add_argument("--n-episodes", type=int, default=5)
args = parser.parse_args()

runs = sorted(pathlib.Path(args.folder, "anq").glob(f"{args.env}_*"), key=lambda p: int(p.name.rsplit("_", 1)[1]))
if not runs:
    raise SystemExit(f"no zoo run of anq on {args.env} under {args.folder}/anq/: train one first (see the docstring)")
run = runs[-1] if args.exp_id == 0 else pathlib.Path(args.folder, "anq", f"{args.env}_{args.exp_id}")
model_path = run / ("best_model.zip" if args.load_best else f"{args.env}.zip")
if not model_path.is_file():
    raise SystemExit(f"no model at {model_path}")

config = yaml.load((run / args.env / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
print(f"{model_path}: trained with {dict(config)}")

env = make_vec_env(args.env, n_envs=1, seed=0)
stats = run / args.env / "vecnormalize.pkl"
if stats.is_file():
    env = VecNormalize.load(str(stats), env)
    env.training, env.norm_reward = False, False

model = ANQ.load(model_path, env=env)
print(f"memory: {len(model.memory)} rows after {model.num_timesteps} steps; {model.n_neighbors} neighbours per action")

mean_return, std_return = evaluate_policy(model, env, n_eval_episodes=args.n_episodes, deterministic=True)
print(f"mean return {mean_return:.1f} +- {std_return:.1f} over {args.n_episodes} deterministic episodes")

# Why the first action: the memory rows it came from, as model.explain reports them (docs/explanations.md).
obs = env.reset()
print(model.explain(obs[0]))

"""Offline: a trained model's deterministic policy from 20 new initial states, with and without
Gaussian noise on its actions (sigma in [-1, 1] action units, as ANQ's exploration noise).

    python docs/research/probes/noise_robustness_offline.py MODEL.zip Hopper-v4 0,0.05,0.1 [N_EPISODES]
"""
import sys

import gymnasium as gym
import numpy as np

from sb3_anq import ANQ

path, env_id, sigmas = sys.argv[1], sys.argv[2], [float(s) for s in sys.argv[3].split(",")]
n_episodes = int(sys.argv[4]) if len(sys.argv) > 4 else 20
model, env = ANQ.load(path, device="cpu"), gym.make(env_id)
low, high = env.action_space.low, env.action_space.high
for sigma in sigmas:
    rng = np.random.default_rng(0)
    returns, survived = [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=1000 + episode)  # the same initial states for every sigma
        ret, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            if sigma > 0:
                scaled = 2 * (action - low) / (high - low) - 1 + rng.normal(0, sigma, size=action.shape)
                action = low + (np.clip(scaled, -1, 1) + 1) * 0.5 * (high - low)
            obs, reward, terminated, truncated, _ = env.step(action)
            ret, done = ret + reward, terminated or truncated
        returns.append(ret)
        survived.append(not terminated)
    print(f"sigma {sigma}: return {np.mean(returns):.0f} +- {np.std(returns):.0f}, survived {np.mean(survived):.2f}")

"""
Offline comparison of elite choice rules on one trained model's memory (issue 17; runs on sb3-anq 0.2):
for each "N,k,ridge", rebuild the elite from the N best finished episodes, act with k = 1 (nearest
elite row) or a locally weighted regression over k elite rows with that ridge, and evaluate
deterministic Hopper-v4 episodes (reset seeds 1000, 1001, ...; 10 unless EPISODES is set). N = 0: the
model's own elite (the one its last learning phase chose, which its evaluation acted from).

    python docs/research/probes/elite_rules_offline.py MODEL.zip 10,1,1 10,16,1 30,16,1
    EPISODES=20 python docs/research/probes/elite_rules_offline.py MODEL.zip 0,16,1 0,64,10 20,16,1
"""
import os
import sys, time, numpy as np, gymnasium as gym
from sb3_anq import ANQ
from sb3_anq.anq.policies import EliteEpisodes

path = sys.argv[1]
variants = [v.split(",") for v in sys.argv[2:]]  # "N,k,ridge"
model = ANQ.load(path, device="cpu")
mem = model.memory
keys = mem.live_keys()
rows = mem.get(keys, fields=("observation", "episode_id"))
obs_all = rows["observation"]
env = gym.make("Hopper-v4")
for n, k, ridge in variants:
    n, k, ridge = int(n), int(k), float(ridge)
    if n == 0:
        own = model.elite
        elite = EliteEpisodes(own.keys, own.observations, own.actions, own.returns, own.episode_ids, own.mean, own.std)
        ret = own.returns
    else:
        pos, ret = mem.best_episodes(keys, n)
        elite = EliteEpisodes(keys[pos], obs_all[pos], mem.action_of(keys[pos]), ret, rows["episode_id"][pos], obs_all.mean(0), obs_all.std(0))
    model.policy.elite = elite
    model.policy.elite_neighbors = k
    if k > 1:
        orig = elite.regression_weights
        elite.regression_weights = lambda o, kk, _r=ridge, _f=orig: _f(o, kk, _r)
    tic = time.time(); rets, lens = [], []
    for ep in range(int(os.environ.get("EPISODES", 10))):
        o, _ = env.reset(seed=1000 + ep); done = False; R = 0; L = 0
        while not done:
            a, _ = model.predict(o, deterministic=True)
            o, r, term, trunc, _ = env.step(a); R += r; L += 1; done = term or trunc
        rets.append(R); lens.append(L)
    print(f"N={n:3d} k={k:3d} ridge={ridge:6.2f}: return {np.mean(rets):7.1f} ± {np.std(rets):6.1f}  len {np.mean(lens):6.1f}  elite min ret {ret.min():.0f} max {ret.max():.0f}  ({time.time()-tic:.0f}s)", flush=True)

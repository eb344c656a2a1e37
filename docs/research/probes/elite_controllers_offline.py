"""Offline: evaluate alternative deterministic controllers on a trained model's frozen elite."""
import sys, numpy as np, gymnasium as gym
from sb3_anq import ANQ

path = sys.argv[1]; n_eps = int(sys.argv[2]) if len(sys.argv) > 2 else 10
model = ANQ.load(path, device="cpu")
elite = model.elite
print("elite rows", len(elite), "episodes", elite.n_episodes, "returns", np.unique(elite.returns).round(0))
env = gym.make("Hopper-v4")
low, high = env.action_space.low, env.action_space.high

def act_lwr(obs, k, subset=None):
    e = elite if subset is None else subset
    near, d, w = e.regression_weights(obs[None], k)
    a = np.clip(np.einsum("nk,nka->na", w, e.actions[near]), -1, 1)[0]
    return a, near[0], d[0]

def subset_of(mask):
    """The elite rows marked in ``mask`` (EliteEpisodes.without drops the others)."""
    return elite.without(elite.keys[~mask])

def run(controller, seed0=1000):
    rets, lens, dists = [], [], []
    for ep in range(n_eps):
        obs, _ = env.reset(seed=seed0 + ep); ret = 0.0; ds = []
        state = {}
        for t in range(1000):
            a, d = controller(obs.astype(np.float32), state)
            ds.append(d)
            obs, r, term, trunc, _ = env.step(low + (a + 1) * 0.5 * (high - low)); ret += r
            if term or trunc: break
        rets.append(ret); lens.append(t + 1); dists.append((np.mean(ds), np.mean(ds[-20:])))
    rets = np.array(rets)
    return f"{rets.mean():7.1f} ± {rets.std():6.1f}  len {np.mean(lens):6.1f}  dist mean/last20 {np.mean([x[0] for x in dists]):.2f}/{np.mean([x[1] for x in dists]):.2f}"

def lwr(k):
    def c(obs, state):
        a, near, d = act_lwr(obs, k); return a, d[0]
    return c

def nearest():
    def c(obs, state):
        near, d = elite.nearest(obs[None], 1); return elite.actions[near[0, 0]], d[0, 0]
    return c

ids = np.unique(elite.episode_ids)
ep_ret = {i: elite.returns[elite.episode_ids == i][0] for i in ids}
best = sorted(ids, key=lambda i: -ep_ret[i])
subsets = {n: subset_of(np.isin(elite.episode_ids, best[:n])) for n in (1, 3, 5)}
def lwr_sub(n, k):
    def c(obs, state):
        a, near, d = act_lwr(obs, k, subsets[n]); return a, d[0]
    return c

def policy_predict():
    def c(obs, state):
        a, _ = model.predict(obs, deterministic=True)
        return (a - low) / (high - low) * 2 - 1, 0.0
    return c

tests = {"predict (entry)": policy_predict(), "lwr16": lwr(16), "lwr8": lwr(8), "lwr32": lwr(32), "lwr64": lwr(64), "nearest": nearest(),
         "lwr16 best1": lwr_sub(1, 16), "lwr16 best3": lwr_sub(3, 16), "lwr16 best5": lwr_sub(5, 16)}
for name in (sys.argv[3].split(",") if len(sys.argv) > 3 else tests):
    print(f"{name:18s}", run(tests[name]), flush=True)

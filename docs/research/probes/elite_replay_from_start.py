"""Replay the deterministic policy from each elite episode's own initial MuJoCo state."""
import sys, numpy as np, gymnasium as gym
from sb3_anq import ANQ
model = ANQ.load(sys.argv[1], device="cpu")
elite, mem = model.elite, model.memory
rows = mem.get(elite.keys, fields=("episode_id", "episode_step", "sim_state", "observation"))
env = gym.make("Hopper-v4").unwrapped
nq = env.model.nq


def restart(first):
    """Put the env in the stored MuJoCo state of row ``first``; its observation."""
    env.reset(seed=0)
    s = rows["sim_state"][first]
    env.set_state(s[:nq], s[nq:])
    return env._get_obs()


out = []
for ep in np.unique(rows["episode_id"]):
    sel = rows["episode_id"] == ep
    first = np.flatnonzero(sel)[np.argmin(rows["episode_step"][sel])]
    if rows["episode_step"][first] != 0:
        continue
    obs = restart(first)
    assert np.allclose(obs, rows["observation"][first], atol=1e-5), (obs, rows["observation"][first])
    ret = 0.0
    for t in range(1000):
        a, _ = model.predict(obs.astype(np.float32), deterministic=True)
        obs, r, term, trunc, _ = env.step(a); ret += r
        if term: break
    out.append((elite.returns[first], sel.sum(), ret, t + 1))
for e in out:
    print(f"elite episode return {e[0]:7.1f} length {e[1]:4d} | deterministic replay from its start: return {e[2]:7.1f} length {e[3]:4d}")

def sub(mask):
    """The elite rows marked in ``mask``."""
    return elite.without(elite.keys[~mask])
print("controllers restricted to the episode's own rows, from its own start:")
for ep in np.unique(rows["episode_id"]):
    sel = rows["episode_id"] == ep
    first = np.flatnonzero(sel)[np.argmin(rows["episode_step"][sel])]
    own = sub(elite.episode_ids == ep)
    res = []
    for k in (1, 16):
        obs, ret = restart(first), 0.0
        for t in range(1000):
            if k == 1:
                near, _ = own.nearest(obs[None], 1); a = own.actions[near[0, 0]]
            else:
                near, _, w = own.regression_weights(obs[None], k); a = np.clip(w[0] @ own.actions[near[0]], -1, 1)
            obs, r, term, trunc, _ = env.step(a); ret += r
            if term: break
        res.append((ret, t + 1))
    # open loop: the stored actions in order
    restart(first); ret = 0.0
    order = np.flatnonzero(sel)[np.argsort(rows["episode_step"][sel])]
    for t, i in enumerate(order):
        _, r, term, _, _ = env.step(elite.actions[i]); ret += r
        if term: break
    print(f"elite {elite.returns[first]:7.1f} len {sel.sum():4d} | own nearest row {res[0][0]:7.1f} ({res[0][1]}) | own LWR16 {res[1][0]:7.1f} ({res[1][1]}) | open loop {ret:7.1f} ({t+1})")

"""
Offline probe of issue 17 (not project code): on a trained ANQ model (memory included), what do
the Sim-Encoder's neighbours look like, and can a nearest-neighbour policy reproduce the best
stored episodes? Deterministic Hopper-v4 episodes (reset seeds 1000..1000+n-1) with these choices:

  landed-emb      the landed choice: argmax q over the 10 nearest rows in the Sim-Encoder space
  landed-obs      the same over the 10 nearest rows in the standardised raw observation space
  nn1-emb/obs     the action of the single nearest row
  elite-emb/obs   argmax q over the 3 nearest rows of the 10 best stored episodes (the elite)
  elite1-obs      the action of the nearest elite row (pure closed-loop replay of the best behaviour)

and neighbour statistics over 2000 stored states: overlap of the 10 nearest in the two spaces,
distances, and the spread of the neighbours' actions.

    python -m benchmarks.probes.offline_neighbours runs/base/logs/anq/Hopper-v4_1/Hopper-v4.zip [n_episodes]
"""
import sys

import gymnasium as gym
import numpy as np

from sb3_anq import ANQ

path = sys.argv[1]
n_eps = int(sys.argv[2]) if len(sys.argv) > 2 else 5
model = ANQ.load(path, device="cpu")
memory, policy = model.memory, model.policy
keys = memory.live_keys()
slots = keys % memory.capacity
obs = memory.observations[slots].astype(np.float64)
mu, sd = obs.mean(0), obs.std(0) + 1e-6
zobs = ((obs - mu) / sd).astype(np.float32)
znorm = (zobs**2).sum(1)
q = memory.q_values[slots]
acts = memory.actions[slots]
emb = memory.embeddings[slots]

ep = memory.episode_ids[slots]
uniq, inv = np.unique(ep, return_inverse=True)
ret = np.bincount(inv, weights=memory.rewards[slots].astype(np.float64))
lengths = np.bincount(inv)
top = np.argsort(-ret)[:10]
elite = np.flatnonzero(np.isin(inv, top))
print(f"rows {len(keys)}, episodes {len(uniq)}, elite returns {np.round(ret[top]).astype(int).tolist()}, lengths {lengths[top].tolist()}")


def knn_obs(x, k, rows=None):
    z = ((x - mu) / sd).astype(np.float32)
    if rows is None:
        d = znorm - 2 * zobs @ z
    else:
        d = znorm[rows] - 2 * zobs[rows] @ z
    nearest = np.argpartition(d, k - 1)[:k]
    return nearest if rows is None else rows[nearest]


def knn_emb(x, k, rows=None):
    e = policy.embed(x[None].astype(np.float32))[0]
    if rows is None:
        ks, _ = memory.search(e[None], k, normalized=True)
        return np.searchsorted(keys, ks[0][ks[0] >= 0])
    s = emb[rows] @ e
    return rows[np.argpartition(-s, k - 1)[:k]]


def policy_for(name):
    space, kind = name.split("-")[1], name.split("-")[0]
    knn = knn_emb if space == "emb" else knn_obs
    k = {"landed": 10, "nn1": 1, "elite": 3, "elite1": 1}[kind]
    rows = elite if kind.startswith("elite") else None

    def act(x):
        nb = knn(x, k, rows)
        return acts[nb[np.argmax(q[nb])]]

    return act


env = gym.make("Hopper-v4")
low, high = env.action_space.low, env.action_space.high
print("| choice | mean return | std | mean length | returns |")
print("|---|---|---|---|---|")
for name in ["landed-emb", "landed-obs", "nn1-emb", "nn1-obs", "elite-emb", "elite-obs", "elite1-obs"]:
    act = policy_for(name)
    rets, lens = [], []
    for i in range(n_eps):
        x, _ = env.reset(seed=1000 + i)
        total, steps, done = 0.0, 0, False
        while not done:
            a = act(x.astype(np.float64))
            x, r, term, trunc, _ = env.step(low + (a + 1.0) * 0.5 * (high - low))
            total += r
            steps += 1
            done = term or trunc
        rets.append(total)
        lens.append(steps)
    print(f"| {name} | {np.mean(rets):.0f} | {np.std(rets):.0f} | {np.mean(lens):.0f} | {[int(r) for r in rets]} |")
    sys.stdout.flush()

rng = np.random.default_rng(0)
probe = rng.choice(len(keys), 2000, replace=False)
overlap, d_emb, d_obs, spread_e, spread_o, same_ep_e, same_ep_o = [], [], [], [], [], [], []
for i in probe:
    ne = knn_emb(obs[i], 11)
    no = knn_obs(obs[i], 11)
    ne, no = ne[ne != i][:10], no[no != i][:10]
    overlap.append(len(np.intersect1d(ne, no)) / 10)
    d_obs.append(np.sqrt(((zobs[ne] - zobs[i]) ** 2).sum(1)).mean() / max(np.sqrt(((zobs[no] - zobs[i]) ** 2).sum(1)).mean(), 1e-9))
    d_emb.append(np.sqrt(np.maximum(2 - 2 * emb[ne] @ emb[i], 0)).mean())
    spread_e.append(acts[ne].std(0).mean())
    spread_o.append(acts[no].std(0).mean())
    same_ep_e.append(np.mean(ep[ne] == ep[i]))
    same_ep_o.append(np.mean(ep[no] == ep[i]))
print()
print(f"over 2000 stored states, their 10 nearest other rows:")
print(f"  overlap of the Sim-Encoder's 10 and the raw-observation 10: {np.mean(overlap):.2f}")
print(f"  raw-observation distance of the encoder's neighbours / of the raw nearest: {np.median(d_obs):.2f} (median)")
print(f"  Euclidean embedding distance of the encoder's neighbours: {np.median(d_emb):.2f} (median)")
print(f"  share from the query's own episode: encoder {np.mean(same_ep_e):.2f}, raw {np.mean(same_ep_o):.2f}")
print(f"  std of their actions (mean over dims): encoder {np.mean(spread_e):.2f}, raw {np.mean(spread_o):.2f}, all rows {acts.std(0).mean():.2f}")

"""Offline, acting only (issue 17, session 15): the entry's regression over the 16 nearest rows of the
whole elite, against the same regression over the rows of ONE elite episode (the nearest row's; kept
while its nearest row is within `hyst` times the distance of the elite's nearest row), optionally only
over that episode's steps within 20 of the last matched step. Same final model, same initial states
(reset seeds 1000, 1001, ...). `lwr` repeats `EliteEpisodes.regression_weights` (tricube weights, ridge 1)
in float64 over any subset of the elite rows, which the library's method does not take; its "entry"
row is that reimplementation (rounding alone moves a chaotic 1000-step rollout: docs/research, session 15).

    python docs/research/probes/elite_one_episode_offline.py MODEL.zip Hopper-v4 20
"""
import sys, time, numpy as np, gymnasium as gym
from sb3_anq import ANQ
path, env_id, n_eps = sys.argv[1], sys.argv[2], int(sys.argv[3])
model = ANQ.load(path, device="cpu"); elite = model.policy.elite; mem = model.memory
Z = elite._points.astype(np.float64); A = elite.actions.astype(np.float64); ep = elite.episode_ids
st = mem.get(elite.keys, fields=("episode_step",))["episode_step"]
env = gym.make(env_id)

def lwr(z, idx, k, ridge=1.0):
    d = np.sqrt(((Z[idx] - z) ** 2).sum(1)); k = min(k, len(idx))
    near = np.argsort(d, kind="stable")[:k]; rows, dist = idx[near], d[near]
    diffs = Z[rows] - z; scale = max(dist[-1], 1e-9) * 1.0001
    w = (1 - np.minimum(dist / scale, 1.0) ** 3) ** 3
    X = np.concatenate([np.ones((k, 1)), diffs], 1); G = (X * w[:, None]).T @ X
    P = np.eye(X.shape[1]) * ridge; P[0, 0] = 0
    coef = np.linalg.solve(G + P, (X * w[:, None]).T)[0]
    return np.clip(coef @ A[rows], -1, 1), rows[np.argmax(coef)]

def run(mode, k=16, hyst=1.5, window=20):
    rets, lens = [], []
    for e in range(n_eps):
        obs, _ = env.reset(seed=1000 + e); done = False; R = 0.0; L = 0; cur = None; cur_t = 0
        while not done:
            z = elite.standardize(obs[None])[0]
            if mode == "entry":
                a, _ = lwr(z, np.arange(len(Z)), k)
            else:
                d = ((Z - z) ** 2).sum(1); j0 = int(np.argmin(d))
                if cur is not None:
                    mask = ep == cur
                    if mode == "window":
                        mask &= np.abs(st - cur_t) <= window
                    if not mask.any() or d[mask].min() > (hyst ** 2) * d[j0]:
                        cur = None
                if cur is None:
                    cur = ep[j0]; mask = ep == cur
                    if mode == "window":
                        mask &= np.abs(st - st[j0]) <= window
                a, jm = lwr(z, np.flatnonzero(mask), k)
                cur_t = st[jm]
            low, high = env.action_space.low, env.action_space.high
            obs, r, term, trunc, _ = env.step(low + (a + 1) * 0.5 * (high - low))
            R += r; L += 1; done = term or trunc
        rets.append(R); lens.append(L)
    return np.mean(rets), np.std(rets), np.mean(np.array(lens) >= 1000)
tag = [p for p in path.split("/") if p.startswith("seed")][0]
for mode, hyst in (("entry", 0), ("episode", 1.5), ("window", 1.5), ("episode", 1.0)):
    tic = time.time(); m, s, surv = run(mode, hyst=hyst)
    print(f"{tag} {mode:8s} hyst {hyst}: {m:7.1f} ± {s:6.1f} survived {surv:.2f} ({time.time()-tic:.0f}s)", flush=True)

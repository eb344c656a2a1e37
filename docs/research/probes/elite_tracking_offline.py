"""From random resets: track the elite episode whose start is nearest (its nearest row), against the policy's own choice."""
import sys, numpy as np, gymnasium as gym
from sb3_anq import ANQ
model = ANQ.load(sys.argv[1], device="cpu"); n = int(sys.argv[2]) if len(sys.argv) > 2 else 20
elite, mem = model.elite, model.memory
rows = mem.get(elite.keys, fields=("episode_id", "episode_step", "observation"))
env = gym.make("Hopper-v4")
low, high = env.action_space.low, env.action_space.high
eps = np.unique(rows["episode_id"])
subs, starts, steps = {}, [], {}
for ep in eps:
    m = elite.episode_ids == ep
    subs[ep] = elite.without(elite.keys[~m])
    steps[ep] = rows["episode_step"][m]
    first = np.flatnonzero(m)[np.argmin(rows["episode_step"][m])]
    starts.append(elite.standardize(rows["observation"][first][None])[0])
starts = np.array(starts)
def run(mode):
    rets = []
    for i in range(n):
        obs, _ = env.reset(seed=2000 + i); ret = 0.0
        ep = eps[np.argmin(((elite.standardize(obs[None])[0] - starts) ** 2).sum(1))]
        own = subs[ep]
        for t in range(1000):
            if mode == "policy":
                a, _ = model.predict(obs.astype(np.float32), deterministic=True)
            else:
                if mode == "track":
                    near, _ = own.nearest(obs[None], 1); j = near[0, 0]
                else:  # track-window: only rows within +-25 steps of t
                    z = own.standardize(obs[None]); ok = np.abs(steps[ep] - t) <= 25
                    if not ok.any(): ok[:] = True
                    d = ((own._points - z) ** 2).sum(1); d[~ok] = np.inf; j = int(np.argmin(d))
                a = low + (own.actions[j] + 1) * 0.5 * (high - low)
            obs, r, term, trunc, _ = env.step(a); ret += r
            if term or trunc: break
        rets.append(ret)
    rets = np.array(rets); return f"{rets.mean():7.1f} ± {rets.std():6.1f} [{rets.min():.0f}, {rets.max():.0f}]"
print("elite returns", np.unique(elite.returns).round(0))
for mode in ("policy", "track", "track-window"):
    print(f"{mode:13s}", run(mode), flush=True)

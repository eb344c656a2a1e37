"""The elite choice of a git revision (old) against the working tree (new) on one saved model: bit-identity and
microseconds per call. `python docs/research/probes/elite_choice_speed.py MODEL.zip REV` (run from the repository root)."""
import subprocess
import sys
import time
import types

import numpy as np
src_old = subprocess.run(["git", "show", f"{sys.argv[2]}:sb3_anq/anq/policies.py"], capture_output=True, text=True).stdout
from sb3_anq import ANQ
import sb3_anq.anq.policies as NEW
old_mod = types.ModuleType("old_policies"); old_mod.__dict__["__name__"] = "old_policies"
exec(compile(src_old, "old_policies.py", "exec"), old_mod.__dict__)
m = ANQ.load(sys.argv[1]); pol = m.policy; el = pol.elite
obs = m.memory.get(m.memory.live_keys()[-3000:], fields=("observation",))["observation"].astype(np.float32)
old_el = old_mod.EliteEpisodes(el.keys, el.observations, el.actions, el.returns, el.episode_ids, el.mean, el.std)
new_el = el
def run(e):
    pol.elite = e
    cls = old_mod.ANQPolicy if e is old_el else NEW.ANQPolicy
    f = lambda o: cls._choose_from_elite(pol, o)
    outs = []; t = time.perf_counter()
    for o in obs: outs.append(f(o[None]))
    return (time.perf_counter() - t) / len(obs) * 1e6, outs, f(obs[:64])
ts = {"old": [], "new": []}
for rep in range(3):
    for lab, e in (("old", old_el), ("new", new_el)):
        dt, outs, batch = run(e); ts[lab].append(round(dt)); globals()[lab] = (outs, batch)
F = ("actions", "chosen", "keys", "similarities", "weights")
same = all(all(np.array_equal(getattr(a, f), getattr(b, f)) for f in F) for a, b in zip(old[0] + [old[1]], new[0] + [new[1]]))
print("us per call", ts, "bit-identical (3000 single + one batch of 64):", same)

"""
Probe E of issue 17 (not project code): directed exploration that perturbs the best stored
episodes (self-imitation / Go-Explore flavour), on the landed ANQ, by patching the choice.

After each learning phase the E_N stored episodes with the highest (undiscounted) return are the
elite; their rows, with the phase's embeddings, form a small brute-force index. An exploring
episode is, with probability E_P (drawn at its first step), an elite episode: at every step the
action is the stored action of the highest-q row among the E_K elite rows nearest to the current
state (cosine on the Sim-Encoder's embeddings), plus the landed exploration noise. So new episodes
are noisy closed-loop replays of the best behaviour stored: when one survives longer it becomes
elite in turn (hill-climbing in trajectory space). The other exploring episodes use the landed choice.

E_SPACE: "emb" (default) or "obs" (nearest elite rows by the Euclidean distance of the standardised
raw observations, mean and std of the memory at the phase). E_K: how many nearest elite rows the
highest-q one is taken from (1: the nearest elite row's action, a closed-loop replay).

E_EVAL: "landed" (default: the deterministic policy is the landed argmax choice over all rows) or
"elite" (the deterministic policy also acts from the elite rows only). Either way the action is a
stored action and the chosen row is reported.
"""
from __future__ import annotations

import os

import numpy as np

import sb3_anq.anq.anq as anq_module
from benchmarks.probes import diagnostics

N = int(os.environ.get("E_N", "10"))
P = float(os.environ.get("E_P", "0.5"))
KE = int(os.environ.get("E_K", "3"))
EVAL = os.environ.get("E_EVAL", "landed")
SPACE = os.environ.get("E_SPACE", "emb")  # "emb": Sim-Encoder cosine; "obs": standardised raw observation, Euclidean

STATE: dict = {"elite_ids": set(), "landed_ids": set(), "keys": None, "emb": None, "active": False, "n_elite_eps": 0, "elite_steps": 0, "steps": 0}


def install() -> None:
    orig_train = anq_module.ANQ.train
    landed = diagnostics.INNER["choose"]
    rng = np.random.default_rng(12345)

    def episode_table(memory):
        keys = memory.live_keys()
        slots = keys % memory.capacity
        ep = memory.episode_ids[slots] * 1024 + memory.env_indices[slots]
        uniq, inv = np.unique(ep, return_inverse=True)
        ret = np.bincount(inv, weights=memory.rewards[slots].astype(np.float64))
        ended = np.zeros(len(uniq), bool)
        np.logical_or.at(ended, inv, memory.terminated[slots] | memory.truncated[slots])
        first = np.zeros(len(uniq), np.int64)
        first[inv] = memory.episode_ids[slots]
        return keys, slots, inv, ret, ended, first, np.bincount(inv)

    for name in ("elite", "landed"):
        diagnostics.EXTRA.update({f"E_{name}_eps": 0, f"E_{name}_ret": 0.0, f"E_{name}_len": 0.0})
    diagnostics.EXTRA.update(E_elite_step_frac=0.0, E_elite_rows=0, E_elite_min_return=0.0)

    def train(self, gradient_steps, batch_size=512):
        memory = self.replay_buffer
        diagnostics.EXTRA["E_elite_step_frac"] = STATE["elite_steps"] / max(STATE["steps"], 1)
        STATE["elite_steps"] = STATE["steps"] = 0
        # training episodes since the last phase, by how they were driven (both with the noise)
        keys, slots, inv, ret, ended, first, lengths = episode_table(memory)
        for name, pool in (("elite", STATE["elite_ids"]), ("landed", STATE["landed_ids"])):
            sel = ended & np.isin(first, list(pool)) if pool else np.zeros(len(ret), bool)
            diagnostics.EXTRA[f"E_{name}_eps"] = int(sel.sum())
            diagnostics.EXTRA[f"E_{name}_ret"] = float(ret[sel].mean()) if sel.any() else 0.0
            diagnostics.EXTRA[f"E_{name}_len"] = float(lengths[sel].mean()) if sel.any() else 0.0
        STATE["elite_ids"], STATE["landed_ids"] = set(), set()
        orig_train(self, gradient_steps, batch_size)
        # the elite, with this phase's embeddings (used from now on; reported in the next row)
        keys, slots, inv, ret, ended, first, lengths = episode_table(memory)
        ret = np.where(ended, ret, -np.inf)
        top = np.argsort(-ret)[:N]
        mine = np.isin(inv, top)
        STATE["keys"] = keys[mine]
        if SPACE == "obs":
            obs = memory.observations[slots].astype(np.float64)
            STATE["mu"], STATE["sd"] = obs.mean(0), obs.std(0) + 1e-6
            STATE["emb"] = np.ascontiguousarray(((obs[mine] - STATE["mu"]) / STATE["sd"]).astype(np.float32))
            STATE["norm2"] = (STATE["emb"] ** 2).sum(1)
        else:
            STATE["emb"] = np.ascontiguousarray(memory.embeddings[slots[mine]])
        diagnostics.EXTRA["E_elite_rows"] = int(mine.sum())
        diagnostics.EXTRA["E_elite_min_return"] = float(ret[top].min()) if len(top) else 0.0

    def elite_choice(self, observations):
        memory = self.memory
        if SPACE == "obs":  # minus the squared Euclidean distance (up to a per-query constant)
            z = ((np.asarray(observations, np.float64).reshape(len(observations), -1) - STATE["mu"]) / STATE["sd"]).astype(np.float32)
            sims = 2 * z @ STATE["emb"].T - STATE["norm2"]
        else:
            e = self.embed(observations)  # (n, d), unit norm
            sims = e @ STATE["emb"].T  # (n, n_elite)
        k = min(KE, sims.shape[1])
        near = np.argpartition(-sims, k - 1, axis=1)[:, :k]
        ek = STATE["keys"][near]  # (n, k)
        q = memory.q_values[ek % memory.capacity]
        chosen = ek[np.arange(len(ek)), q.argmax(1)]
        return memory.actions[chosen % memory.capacity].copy(), chosen, ek, np.take_along_axis(sims, near, 1)

    def choose(self, observations, explore=False):
        if STATE["keys"] is None or self.memory is None or len(observations) != 1:
            return landed(self, observations, explore)
        if explore:
            STATE["steps"] += 1
            if int(self.memory._env_episode_steps[0]) == 0:  # the first step of a new training episode
                STATE["active"] = bool(rng.random() < P)
                STATE["n_elite_eps"] += int(STATE["active"])
                STATE["elite_ids" if STATE["active"] else "landed_ids"].add(int(self.memory._env_episode_ids[0]))
            if STATE["active"]:
                STATE["elite_steps"] += 1
                return elite_choice(self, observations)
            return landed(self, observations, explore)
        if EVAL == "elite":
            return elite_choice(self, observations)
        return landed(self, observations, explore)

    anq_module.ANQ.train = train
    diagnostics.INNER["choose"] = choose

"""
Probe A of issue 17 (not project code): state-action values at the state where the choice is made,
DAC-MDP style (Shrestha et al., ICLR 2021), on the landed ANQ, by patching.

At a state s (a row's s_t+1 in the learning phase, or the observation when acting):
  * a wide state search: the K nearest stored rows j (cosine, squared distance ds2_j = 2 - 2 cos);
  * candidate actions: the stored actions a_c of the C nearest of them (C <= K);
  * Q(s, a_c) = mean of q_j over the M rows j among the K whose joint distance
        d2_j(c) = ds2_j + lambda * ||a_j - a_c||^2
    is smallest (a re-ranking of the state search by action distance), minus a pessimism term
        kappa * (std of those q_j) / sqrt(M)  +  beta * mean_j sqrt(d2_j(c));
    q_j = r_j + gamma v(s'_j) is each row's own one-step target, so this is a kernel (nearest
    neighbour) estimate of the state-action value of a_c at s;
  * the backup is v(s) = max_c Q(s, a_c) (policy iteration in memory, diagnosis point 1), iterated
    (Jacobi, warm start) together with the shipped trajectory lower bound when it is on;
  * acting: the candidate with the highest Q(s, a_c); the action is that stored row's action (a
    stored action: the white-box rule holds, the chosen row is reported as the chosen key).

lambda is set at each phase so that the median action term equals the median state term over
the phase's searches (both count about equally), unless A_LAMBDA is given.

Settings (environment variables): A_K (32), A_C (10), A_M (5), A_KAPPA (0.0), A_BETA (0.0),
A_LAMBDA ("auto"), A_MAXIT (300, sweeps per phase at most), A_BACKUP ("max" or "mean": keep the
landed neighbour-mean backup and use A only to act).
"""
from __future__ import annotations

import os

import numpy as np
import scipy.sparse as sp

import sb3_anq.anq.anq as anq_module
import sb3_anq.anq.policies as policies
from benchmarks.probes import diagnostics
from sb3_anq.common.memory import sorted_positions
from sb3_anq.common.q_iteration import QIterationResult, trajectory_terms

K = int(os.environ.get("A_K", "32"))
C = int(os.environ.get("A_C", "10"))
M = int(os.environ.get("A_M", "5"))
KAPPA = float(os.environ.get("A_KAPPA", "0.0"))
BETA = float(os.environ.get("A_BETA", "0.0"))
LAMBDA = os.environ.get("A_LAMBDA", "auto")
MAXIT = int(os.environ.get("A_MAXIT", "300"))
BACKUP = os.environ.get("A_BACKUP", "max")

STATE: dict = {"lam": None, "model": None, "stash": None, "acts": 0, "switch": 0}


def _candidate_sets(R, ds2, valid, actions, lam, chunk=20000):
    """Per row and candidate: the M row positions nearest to (s, a_c), their weights, the penalty."""
    n = len(R)
    idx = np.zeros((n, C, M), dtype=np.int64)
    w = np.zeros((n, C, M), dtype=np.float32)
    pen = np.zeros((n, C), dtype=np.float32)
    cand_ok = valid[:, :C].copy()
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        r = np.where(valid[s:e], R[s:e], 0)
        act = actions[r]  # (b, K, d)
        da2 = ((act[:, :C, None, :] - act[:, None, :, :]) ** 2).sum(-1)  # (b, C, K)
        d2 = ds2[s:e, None, :] + lam * da2
        d2 = np.where(valid[s:e, None, :], d2, np.inf)
        sel = np.argpartition(d2, M - 1, axis=2)[:, :, :M]
        dsel = np.take_along_axis(d2, sel, axis=2)
        ok = np.isfinite(dsel)
        idx[s:e] = np.take_along_axis(np.broadcast_to(r[:, None, :], d2.shape), sel, axis=2)
        cnt = np.maximum(ok.sum(-1, keepdims=True), 1)
        w[s:e] = ok / cnt
        pen[s:e] = BETA * (np.sqrt(np.where(ok, dsel, 0.0)) * w[s:e]).sum(-1)
    return idx, w, pen, cand_ok


def _values(q, idx, w, pen, cand_ok):
    """Q(s, a_c) for every row and candidate: (n, C)."""
    g = q[idx]
    mean = (g * w).sum(-1)
    if KAPPA:
        var = (np.square(g - mean[..., None]) * w).sum(-1)
        cnt = np.maximum((w > 0).sum(-1), 1)
        mean = mean - KAPPA * np.sqrt(var / cnt)
    mean = mean - pen
    return np.where(cand_ok, mean, -np.inf)


def _auto_lambda(R, ds2, valid, actions):
    n = len(R)
    pick = np.random.default_rng(0).choice(n, size=min(n, 5000), replace=False)
    r, ok = R[pick], valid[pick]
    act = actions[np.where(ok, r, 0)]
    da2 = ((act[:, :C, None, :] - act[:, None, :, :]) ** 2).sum(-1)
    both = ok[:, :C, None] & ok[:, None, :]
    ds = ds2[pick][ok]
    da = da2[both]
    return float(np.median(ds) / max(np.median(da), 1e-8)) if len(ds) and len(da) else 1.0


def install() -> None:
    orig_search = anq_module.ANQ._search_next_states
    orig_train = anq_module.ANQ.train

    def search_next_states(self, next_embeddings, terminated, entry_keys):
        saved = self.n_neighbors
        self.n_neighbors = max(K, saved)
        try:
            keys_k, sims_k = orig_search(self, next_embeddings, terminated, entry_keys)
        finally:
            self.n_neighbors = saved
        STATE["stash"] = (keys_k, sims_k)
        return keys_k[:, :saved], sims_k[:, :saved]

    def train(self, gradient_steps, batch_size=512):
        STATE["model"] = self
        # fraction of the choices since the last phase that differ from the landed argmax neighbour
        diagnostics.EXTRA["A_switch"] = STATE["switch"] / max(STATE["acts"], 1)
        STATE["acts"] = STATE["switch"] = 0
        orig_train(self, gradient_steps, batch_size)

    def iterate_q(rewards, terminated, neighbor_rows, q_init, gamma, tolerance, max_iterations, aggregation="mean",
                  successors=None, optimistic=None, weights=None):
        assert optimistic is None and weights is None and aggregation == "mean"
        model = STATE["model"]
        memory = model.replay_buffer
        keys = memory.live_keys()
        keys_k, sims_k = STATE["stash"]
        R = np.where(keys_k >= 0, sorted_positions(keys, keys_k), -1)
        valid = R >= 0
        ds2 = np.maximum(2.0 - 2.0 * np.where(valid, sims_k, 1.0), 0.0).astype(np.float32)
        actions = memory.actions[keys % memory.capacity]
        lam = _auto_lambda(R, ds2, valid, actions) if LAMBDA == "auto" else float(LAMBDA)
        STATE["lam"] = lam
        idx, w, pen, cand_ok = _candidate_sets(R, ds2, valid, actions, lam)
        has = cand_ok.any(1)
        n = len(idx)
        # Q(s, a_c) for all rows and candidates is one sparse matrix-vector product per sweep
        S = sp.csr_matrix((w.reshape(-1), idx.reshape(-1), np.arange(0, n * C * M + 1, M)), shape=(n * C, n))
        neg = np.where(cand_ok, -pen, -np.inf).astype(np.float32)
        rewards = np.asarray(rewards, np.float32)
        boot = (gamma * (~np.asarray(terminated, bool))).astype(np.float32)
        q = np.asarray(q_init, np.float32).copy()
        if successors is not None:
            partial, discount, end_rows = trajectory_terms(successors, rewards, gamma)
            bounded = np.flatnonzero(end_rows != np.arange(len(q)))
            partial, discount, end_rows = partial[bounded], discount[bounded], end_rows[bounded]
        nvalid = neighbor_rows >= 0
        if BACKUP != "max":
            cnt = np.maximum(nvalid.sum(1), 1)
            rr = np.repeat(np.arange(n), nvalid.sum(1))
            Smean = sp.csr_matrix(((1.0 / cnt)[rr].astype(np.float32), neighbor_rows[nvalid], np.r_[0, np.cumsum(nvalid.sum(1))]), shape=(n, n))

        def q_sa(q):
            m = (S @ q).reshape(n, C)
            if KAPPA:
                m = m - KAPPA * np.sqrt(np.maximum((S @ (q * q)).reshape(n, C) - m * m, 0.0) / M)
            return m + neg

        change, it = np.inf, 0
        while it < min(MAXIT, max_iterations):
            if BACKUP == "max":
                v = np.where(has, q_sa(q).max(1), 0.0).astype(np.float32)
            else:
                v = (Smean @ q).astype(np.float32)
            q_new = rewards + boot * v
            if successors is not None:
                q_new[bounded] = np.maximum(q_new[bounded], partial + discount * q[end_rows])
            change = float(np.max(np.abs(q_new - q))) if len(q) else 0.0
            q = q_new
            it += 1
            if change < tolerance:
                break
        # median distance to the 2nd nearest stored state (the 1st is usually the row's own successor, at 0)
        diagnostics.EXTRA.update(A_ds2nd=float(np.median(np.sqrt(ds2[:, 1][valid[:, 1]]))) if valid[:, 1].any() else 0.0,
                                 A_dK=float(np.median(np.sqrt(ds2[valid]))) if valid.any() else 0.0)
        diagnostics.EXTRA.update(A_lambda=lam, A_sweeps=it, A_change=change, A_pen=float(pen[cand_ok].mean()) if cand_ok.any() else 0.0)
        if BACKUP == "max" and len(q):
            Qc = q_sa(q)
            # how much the state-action choice differs from the landed argmax of neighbour q
            nq = np.where(valid[:, : model.n_neighbors], q[np.where(valid, R, 0)][:, : model.n_neighbors], -np.inf)
            diagnostics.EXTRA["A_backup_gain"] = float(np.mean((np.where(has, Qc.max(1), 0) - np.where(has, nq.max(1), 0))[has]))
        return QIterationResult(q, it, change, bool(change < tolerance))

    def choose(self, observations, explore=False):
        memory = self.memory
        lam = STATE["lam"]
        if memory is None or lam is None or not memory.is_indexed:
            return orig_choose(self, observations, explore)
        keys, sims = memory.search(self.embed(observations), max(K, self.n_neighbors), normalized=True)
        cap = memory.capacity
        valid = keys >= 0
        if not valid.any(1).all():
            return orig_choose(self, observations, explore)
        rows = np.where(valid, keys, 0) % cap  # slots serve as "positions" here
        ds2 = np.maximum(2.0 - 2.0 * np.where(valid, sims, 1.0), 0.0).astype(np.float32)
        act = memory.actions[rows]
        da2 = ((act[:, :C, None, :] - act[:, None, :, :]) ** 2).sum(-1)
        d2 = np.where(valid[:, None, :], ds2[:, None, :] + lam * da2, np.inf)
        sel = np.argpartition(d2, M - 1, axis=2)[:, :, :M]
        dsel = np.take_along_axis(d2, sel, axis=2)
        ok = np.isfinite(dsel)
        cnt = np.maximum(ok.sum(-1, keepdims=True), 1)
        w = ok / cnt
        g = memory.q_values[np.take_along_axis(np.broadcast_to(rows[:, None, :], d2.shape), sel, axis=2)]
        mean = (g * w).sum(-1)
        if KAPPA:
            mean = mean - KAPPA * np.sqrt((np.square(g - mean[..., None]) * w).sum(-1) / cnt[..., 0])
        mean = mean - BETA * (np.sqrt(np.where(ok, dsel, 0.0)) * w).sum(-1)
        mean = np.where(valid[:, :C], mean, -np.inf)
        best = mean.argmax(1)
        n = len(keys)
        chosen = keys[np.arange(n), best]
        base = np.argmax(np.where(valid[:, : self.n_neighbors], memory.q_values[rows[:, : self.n_neighbors]], -np.inf), axis=1)
        STATE["acts"] += n
        STATE["switch"] += int((best != base).sum())
        return memory.actions[chosen % cap].copy(), chosen, keys, sims

    orig_choose = diagnostics.LANDED_CHOOSE  # before the first phase, and where nothing is found
    anq_module.ANQ._search_next_states = search_next_states
    anq_module.ANQ.train = train
    anq_module.iterate_q = iterate_q
    diagnostics.INNER["choose"] = choose  # under the diagnostics' wrapper, which counts its chosen rows

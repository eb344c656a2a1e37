"""
Probe D of issue 17 (not project code): best-of-n-step backups along stored trajectories (GEM,
Hu et al., ICML 2021), on the landed ANQ's neighbour-mean backup, by patching ``iterate_q``.

GEM's target is computed backwards along a stored trajectory, R_t = r_t + gamma * max(R_t+1, v(s_t+1)):
the best over n of the n-step return along what was actually done plus gamma^n v(s_t+n). Its fixed
point, over every row at once (Jacobi sweeps, as the landed iteration), is

    q_t = r_t + gamma * max( v(s_t+1), q_succ(t) )         (succ(t): the next stored row of t's episode)

with v(s_t+1) the landed mean over the neighbours of s_t+1; at a terminal step q_t = r_t; where the
row has no stored successor, q_t = r_t + gamma v(s_t+1). Never below the one-step target; it joins
the good start of a stored trajectory with the value found elsewhere (unlike the landed whole-trajectory
bound, which it contains: unrolling the max gives every n, including the trajectory's end).

D_MODE: "gem" (above; default) or "gem_tau": max replaced by an expectile-free soft form
    max(v, q_succ) -> v + D_TAU * max(q_succ - v, 0)   (D_TAU in [0, 1]; 1 = gem, 0 = landed).
"""
from __future__ import annotations

import os

import numpy as np
import scipy.sparse as sp

import sb3_anq.anq.anq as anq_module
from benchmarks.probes import diagnostics
from sb3_anq.common.q_iteration import QIterationResult

TAU = float(os.environ.get("D_TAU", "1.0"))


def install() -> None:
    def iterate_q(rewards, terminated, neighbor_rows, q_init, gamma, tolerance, max_iterations, aggregation="mean",
                  successors=None, optimistic=None, weights=None):
        assert optimistic is None and aggregation == "mean"
        n, k = neighbor_rows.shape
        valid = neighbor_rows >= 0
        if weights is None:
            w = valid.astype(np.float64)
        else:
            w = np.where(valid, weights, 0.0)
        tot = w.sum(1, keepdims=True)
        w = np.divide(w, tot, out=np.zeros_like(w), where=tot > 0)
        P = sp.csr_matrix((w[valid].astype(np.float32), neighbor_rows[valid], np.r_[0, np.cumsum(valid.sum(1))]), shape=(n, n))
        rewards = np.asarray(rewards, np.float32)
        boot = (gamma * (~np.asarray(terminated, bool))).astype(np.float32)
        # the successor only where the row did not terminate (after a termination nothing follows)
        succ = np.full(n, -1, np.int64) if successors is None else np.asarray(successors, np.int64)
        has = (succ >= 0) & (boot > 0)
        at = np.flatnonzero(has)
        nxt = succ[at]
        q = np.asarray(q_init, np.float32).copy()
        change, it, lifted = np.inf, 0, 0.0
        while it < max_iterations:
            v = (P @ q).astype(np.float32)
            gain = np.maximum(q[nxt] - v[at], 0.0)
            v[at] += np.float32(TAU) * gain
            q_new = rewards + boot * v
            change = float(np.max(np.abs(q_new - q))) if n else 0.0
            q = q_new
            it += 1
            if change < tolerance:
                break
        lifted = float((gain > 0).mean()) if len(at) else 0.0
        diagnostics.EXTRA.update(D_sweeps=it, D_change=change, D_lifted=lifted,
                                 D_gain=float(gain.mean()) if len(at) else 0.0)
        return QIterationResult(q, it, change, bool(change < tolerance))

    anq_module.iterate_q = iterate_q

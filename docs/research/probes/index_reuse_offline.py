"""Offline (issue 17, session 15): can a learning phase keep last phase's HNSW graph instead of
rebuilding it? On a trained model's memory, simulate phases: N_UPDATES contrastive minibatches of 512
(a phase does 100) move the encoder, and a window of WINDOW rows slides on by 10,000 (the FIFO trim
and the new rows). Each phase compares a fresh build over the new embeddings with the previous
graph reused: trimmed nodes dropped (their links removed, each neighbour list compacted), the
survivors' vectors replaced by their new embeddings, the new rows inserted with FAISS's `add`.
Recall@10 at efSearch 10 against exact search, over 1000 random rows.

    python docs/research/probes/index_reuse_offline.py MODEL.zip N_PHASES WINDOW N_UPDATES
    python docs/research/probes/index_reuse_offline.py MODEL.zip 3 100000 100
"""
import sys, time, numpy as np, faiss, torch as th
from sb3_anq import ANQ
from sb3_anq.common.hnsw import HNSWIndex
from sb3_anq.anq.policies import contrastive_loss
faiss.omp_set_num_threads(1); th.set_num_threads(1)
model = ANQ.load(sys.argv[1], device="cpu")
n_phases, window, step = int(sys.argv[2]), int(sys.argv[3]), 10000
mem, pol = model.memory, model.policy
keys = mem.live_keys()
rows = mem.get(keys, fields=("observation", "next_observation"))
X = model._encoder_inputs(rows["observation"]).astype(np.float32); Xn = model._encoder_inputs(rows["next_observation"]).astype(np.float32)
rng = np.random.default_rng(0)

def embed():
    e = pol.embed(X).astype(np.float32); faiss.normalize_L2(e); return e

def reuse(index, keep, vectors_kept, vectors_new):
    g = index.graph(); levels = g["levels"].astype(np.int64); offsets = g["offsets"].astype(np.int64); nb = g["neighbors"]
    n = len(levels); sizes = np.diff(offsets)
    new_id = np.where(keep, np.cumsum(keep) - 1, -1)
    kept_nodes = np.flatnonzero(keep)
    node_of_slot = np.repeat(np.arange(n), sizes)
    slot_kept = keep[node_of_slot]
    vals = nb[slot_kept].astype(np.int64)
    mapped = np.where(vals >= 0, new_id[np.maximum(vals, 0)], -1)
    nodes = node_of_slot[slot_kept]
    pos = np.flatnonzero(slot_kept) - offsets[nodes]
    m = int(g["build"][0])
    level = np.where(pos < 2 * m, 0, 1 + (pos - 2 * m) // m)
    seg_start_pos = np.where(level == 0, 0, 2 * m + (level - 1) * m)
    new_sizes = sizes[kept_nodes]
    new_offsets = np.concatenate([[0], np.cumsum(new_sizes)])
    base = new_offsets[new_id[nodes]] + seg_start_pos  # segment start in the new array
    valid = mapped >= 0
    seg_key = new_id[nodes] * 64 + level
    # rank of each valid slot within its segment
    c = np.cumsum(valid)
    first = np.r_[True, seg_key[1:] != seg_key[:-1]]
    seg_first_idx = np.maximum.accumulate(np.where(first, np.arange(len(seg_key)), 0))
    before = c[seg_first_idx] - valid[seg_first_idx]
    rank = c - before - 1
    out = np.full(new_offsets[-1], -1, dtype=nb.dtype)
    out[(base + rank)[valid]] = mapped[valid]
    new_levels = levels[kept_nodes]
    entry, max_level = (int(x) for x in g["entry"])
    if not keep[entry]:
        max_level = int(new_levels.max()) - 1
        entry_new = int(np.flatnonzero(new_levels == max_level + 1)[0])
    else:
        entry_new = int(new_id[entry])
    graph = {"levels": new_levels.astype(g["levels"].dtype), "offsets": new_offsets.astype(g["offsets"].dtype), "neighbors": out,
             "entry": np.array([entry_new, max_level]), "build": g["build"]}
    idx = HNSWIndex.from_graph(vectors_kept, graph, 10)
    idx.add(vectors_new)
    return idx

def recall(idx, E):
    qi = rng.choice(len(E), 1000, replace=False); Q = np.ascontiguousarray(E[qi])
    exact = np.argpartition(-(Q @ E.T), 10, axis=1)[:, :10]
    _, ids = idx.search(Q, 10)
    return np.mean([len(set(a) & set(b)) / 10 for a, b in zip(ids, exact)])

E = embed()
lo, hi = 0, window
reused = HNSWIndex(64, 16, 10, 16); reused.add(np.ascontiguousarray(E[lo:hi]))
for p in range(1, n_phases + 1):
    pol.set_training_mode(True)
    for _ in range(int(sys.argv[4])):
        b = rng.integers(lo, hi, 512)
        loss = contrastive_loss(pol.encoder(th.as_tensor(X[b])), pol.encoder(th.as_tensor(Xn[b])), pol.temperature)
        pol.optimizer.zero_grad(); loss.backward(); pol.optimizer.step()
    pol.set_training_mode(False)
    E = embed(); nlo, nhi = lo + step, hi + step
    keep = np.arange(lo, hi) >= nlo
    tic = time.perf_counter(); reused = reuse(reused, keep, np.ascontiguousarray(E[nlo:hi]), np.ascontiguousarray(E[hi:nhi])); tr = time.perf_counter() - tic
    lo, hi = nlo, nhi
    Ew = np.ascontiguousarray(E[lo:hi])
    tic = time.perf_counter(); fresh = HNSWIndex(64, 16, 10, 16); fresh.add(Ew); tf = time.perf_counter() - tic
    print(f"phase {p}: fresh build {tf:.1f}s recall {recall(fresh, Ew):.3f} | reused {tr:.1f}s recall {recall(reused, Ew):.3f}", flush=True)

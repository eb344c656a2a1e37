"""Offline (issue 17, session 15): HNSW build time and recall@10 (efSearch 10, 2000 random rows against
exact search) over a trained model's stored embeddings, for each "M,efConstruction".

    python docs/research/probes/index_build_offline.py MODEL.zip 16,16 16,12 16,8
"""
import sys, time, numpy as np, faiss
from sb3_anq import ANQ
from sb3_anq.common.hnsw import HNSWIndex
faiss.omp_set_num_threads(1)
model = ANQ.load(sys.argv[1], device="cpu")
mem = model.memory
keys = mem.live_keys()
E = np.ascontiguousarray(mem.embeddings[keys % mem.capacity])
print("rows", E.shape, flush=True)
rng = np.random.default_rng(0)
qi = rng.choice(len(E), 2000, replace=False)
Q = np.ascontiguousarray(E[qi])
exact = np.argsort(-(Q @ E.T), axis=1)[:, :10]
def recall(ids):
    return np.mean([len(set(a) & set(b)) / 10 for a, b in zip(ids, exact)])
for spec in sys.argv[2:]:
    m, efc = (int(x) for x in spec.split(","))
    tic = time.perf_counter(); idx = HNSWIndex(E.shape[1], m, 10, efc); idx.add(E); t = time.perf_counter() - tic
    tic = time.perf_counter(); _, ids = idx.search(Q, 10); ts = time.perf_counter() - tic
    print(f"M={m} efC={efc}: build {t:.1f}s recall@10 (ef 10) {recall(ids):.3f} search 2000 {ts*1000:.0f}ms", flush=True)

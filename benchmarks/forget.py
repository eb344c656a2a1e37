"""FORGET at scale: dropping rows with the index rebuilt, against leaving them out at search time.

    python -m benchmarks.forget                      # 250k rows, 64-d embeddings, k = 10
    python -m benchmarks.forget --rows 50000 250000 --threads 2

The memory holds random unit-norm embeddings (an ANQ agent's memory of that size takes hours to
collect and train here; the index, its build and its search see only the embeddings). For each size:

- the time of one ``forget`` of one row: with the index rebuilt (``forget`` then ``index()``, what
  ``forget`` did before the search-time selector; mean of ``--rebuilds``) and as ``forget`` is now
  (the graph kept, the row left out of every later search by FAISS's ID selector until the next
  ``index()``; median of ``--repeats``), the first search after it (it packs the selector's bitmap),
  a later search, and a search of the same query where nothing was forgotten (the per-step path);
- recall@k against an exact search over the live rows, for queries near stored rows (embeddings
  ``uniform`` on the sphere or along ``walks``: ``random_embeddings``), in two cases:
  each query's nearest row forgotten (what the viewer's "what if forgotten" asks), and 10% of the
  rows forgotten at random; for the rebuilt index, the selector, and the index before any forget.
"""

from __future__ import annotations

import argparse
import copy
import time

import faiss
import numpy as np
from gymnasium import spaces

from sb3_anq.memory import ANQMemory

OBSERVATION_SPACE = spaces.Box(-np.inf, np.inf, (1,), np.float32)
ACTION_SPACE = spaces.Box(-1.0, 1.0, (1,), np.float32)


def random_embeddings(n_rows: int, dim: int, data: str, rng: np.random.Generator) -> np.ndarray:
    """
    ``uniform``: independent points on the sphere (the hardest case for a graph search); ``walks``:
    episodes of 1000 rows, each a random walk on the sphere (consecutive rows close, as the states of an
    episode are, and as the Sim-Encoder's contrastive loss makes s_t and s_t+1).
    """
    if data == "uniform":
        return rng.normal(size=(n_rows, dim)).astype(np.float32)
    steps = rng.normal(size=(n_rows, dim)) * (0.05 / np.sqrt(dim))
    steps[::1000] = rng.normal(size=(len(steps[::1000]), dim))  # each episode starts somewhere new
    walks = np.cumsum(steps.reshape(-1, 1000, dim), axis=1).reshape(n_rows, dim)
    return walks.astype(np.float32)


def filled_memory(n_rows: int, dim: int, data: str, seed: int, ef_search: int = 10) -> tuple[ANQMemory, np.ndarray]:
    """A memory of ``n_rows`` rows (a multiple of 1000) with unit-norm embeddings (``random_embeddings``), indexed; and the embeddings."""
    rng = np.random.default_rng(seed)
    batch = 1000
    memory = ANQMemory(n_rows, OBSERVATION_SPACE, ACTION_SPACE, n_envs=batch, ef_search=ef_search)
    zeros = np.zeros((batch, 1), dtype=np.float32)
    for _ in range(n_rows // batch):
        memory.append(zeros, zeros, zeros, zeros[:, 0], np.zeros(batch, dtype=bool))
    embeddings = random_embeddings(len(memory), dim, data, rng)
    faiss.normalize_L2(embeddings)
    memory.set_embeddings(memory.live_keys(), embeddings.copy())
    memory.index()
    return memory, embeddings


def near_queries(embeddings: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` unit-norm queries, each close to a stored row (as a visited state is close to stored ones)."""
    rng = np.random.default_rng(seed + 1)
    noise = rng.normal(size=(n, embeddings.shape[1])) / np.sqrt(embeddings.shape[1])
    queries = np.ascontiguousarray(embeddings[rng.integers(0, len(embeddings), n)] + 0.3 * noise, dtype=np.float32)
    faiss.normalize_L2(queries)
    return queries


def exact_neighbors(memory: ANQMemory, queries: np.ndarray, k: int) -> np.ndarray:
    """The keys of the exact k nearest live rows of each query (inner product)."""
    keys = memory.live_keys()
    flat = faiss.IndexFlatIP(queries.shape[1])
    flat.add(memory.get(keys, fields=("embedding",))["embedding"])
    return keys[flat.search(queries, k)[1]]


def recall(found: np.ndarray, exact: np.ndarray) -> float:
    """Share of the exact neighbours found (``-1``, not found, matches none)."""
    return float(np.mean([len(set(f) & set(e)) for f, e in zip(found.tolist(), exact.tolist())])) / exact.shape[1]


def forget_times(memory: ANQMemory, queries: np.ndarray, k: int, repeats: int, rebuilds: int) -> dict[str, float]:
    """
    Milliseconds: one forget with a rebuild (mean); one without, the first search after it and a later
    search (medians, each beside a search of the same query in the memory where nothing was forgotten).
    """
    keys = memory.live_keys()
    rebuilt = copy.deepcopy(memory)
    tic = time.perf_counter()
    for key in keys[:rebuilds]:
        rebuilt.forget([key])
        rebuilt.index()
    rebuild_ms = (time.perf_counter() - tic) / rebuilds * 1e3
    del rebuilt
    kept = copy.deepcopy(memory)
    seconds = np.zeros((4, repeats))
    for i, key in enumerate(keys[rebuilds : rebuilds + repeats]):
        first, later = queries[(2 * i) % len(queries)][None], queries[(2 * i + 1) % len(queries)][None]
        ticks = [time.perf_counter()]
        kept.forget([key])
        ticks.append(time.perf_counter())
        kept.search(first, k, normalized=True)
        ticks.append(time.perf_counter())
        kept.search(later, k, normalized=True)
        ticks.append(time.perf_counter())
        memory.search(later, k, normalized=True)
        ticks.append(time.perf_counter())
        seconds[:, i] = np.diff(ticks)
    forget, first, later, plain = np.median(seconds, axis=1) * 1e3
    return {"rebuild": rebuild_ms, "selector": forget, "first_search": first, "later_search": later, "plain_search": plain}


def recalls(memory: ANQMemory, queries: np.ndarray, forgotten: np.ndarray, k: int) -> dict[str, float]:
    """Recall@k after forgetting ``forgotten``: the rebuilt index, the selector, and the index before (over all rows)."""
    before = recall(memory.search(queries, k, normalized=True)[0], exact_neighbors(memory, queries, k))
    kept = copy.deepcopy(memory)
    kept.forget(forgotten)
    exact = exact_neighbors(kept, queries, k)
    found = kept.search(queries, k, normalized=True)[0]
    assert not np.isin(found, forgotten).any(), "a forgotten row was returned"
    selector = recall(found, exact)
    kept.index()
    return {"before": before, "selector": selector, "rebuild": recall(kept.search(queries, k, normalized=True)[0], exact)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, nargs="+", default=[250_000])
    parser.add_argument("--dim", type=int, default=64)
    parser.add_argument("--data", nargs="+", choices=["uniform", "walks"], default=["uniform", "walks"])
    parser.add_argument("--k", type=int, default=10, help="neighbours per search (ANQ's n_neighbors)")
    parser.add_argument("--ef-search", type=int, default=10, help="HNSW efSearch (ANQ's default, the paper's ef)")
    parser.add_argument("--queries", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=200, help="forget calls timed without a rebuild")
    parser.add_argument("--rebuilds", type=int, default=1, help="forget calls timed with a rebuild")
    parser.add_argument("--threads", type=int, default=0, help="FAISS threads (0: its default)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.threads:
        faiss.omp_set_num_threads(args.threads)
    print(f"FAISS {faiss.__version__}, {faiss.omp_get_max_threads()} threads; random unit-norm {args.dim}-d embeddings, "
          f"k = {args.k}, efSearch = {args.ef_search}")
    print("\n| rows, embeddings | forget ms, rebuild | forget ms, selector | 1st search after, ms | later search, ms | search, nothing forgotten, ms |"
          " recall@k before | nearest forgotten: rebuild / selector | 10% forgotten: rebuild / selector |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n_rows, data in ((n, d) for n in args.rows for d in args.data):
        memory, embeddings = filled_memory(n_rows, args.dim, data, args.seed, args.ef_search)
        queries = near_queries(embeddings, args.queries, args.seed)
        times = forget_times(memory, queries, args.k, args.repeats, args.rebuilds)
        nearest = np.unique(exact_neighbors(memory, queries, 1)[:, 0])
        tenth = np.random.default_rng(args.seed + 2).choice(memory.live_keys(), n_rows // 10, replace=False)
        one, many = recalls(memory, queries, nearest, args.k), recalls(memory, queries, tenth, args.k)
        print(f"| {n_rows:,}, {data} | {times['rebuild']:.0f} | {times['selector']:.3f} | {times['first_search']:.3f} | {times['later_search']:.3f} |"
              f" {times['plain_search']:.3f} | {one['before']:.3f} | {one['rebuild']:.3f} / {one['selector']:.3f} |"
              f" {many['rebuild']:.3f} / {many['selector']:.3f} |", flush=True)


if __name__ == "__main__":
    main()

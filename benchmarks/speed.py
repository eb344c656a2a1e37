"""Speed benchmark: where ANQ's time goes, measured against baselines in the same process.

    python -m benchmarks.speed                          # everything, Hopper-v4, memory sizes 50k 100k 500k
    python -m benchmarks.speed --sizes 50000 --skip-baselines

Prints one table per part:

1. collection: env steps per second of the raw env with random actions, ANQ collecting (single env,
   memory of ``--collect-rows`` rows, index built), SB3 SAC and SB3 PPO, on the same env;
2. learning phase: seconds of one ``ANQ.train`` at each memory size, split into encoder update,
   re-embedding, index build, all-row neighbour search and Q iteration, with the recall@10 of the
   HNSW search against exact search on the phase's own embeddings;
3. single-query search latency at the largest size: HNSW (the memory's ``search``), the bare FAISS
   call, and exact (flat) search;
4. peak resident memory of the process.

The memory is filled with real transitions of the env under random actions (fast: no policy in
the loop), so the embeddings' structure is that of the real task.
"""

from __future__ import annotations

import argparse
import resource
import time

import faiss
import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO, SAC

from sb3_anq import ANQ


def raw_env_steps_per_second(env_id: str, n_steps: int, seed: int = 0) -> float:
    env = gym.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    tic = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - tic)


_TRANSITIONS: dict[tuple[str, int], dict[str, np.ndarray]] = {}


def random_transitions(env_id: str, n_rows: int, seed: int = 0) -> dict[str, np.ndarray]:
    """``n_rows`` transitions of ``env_id`` under uniform random actions (collected once per process)."""
    cached = next((t for (env, n), t in _TRANSITIONS.items() if env == env_id and n >= n_rows), None)
    if cached is not None:
        return {name: column[:n_rows] for name, column in cached.items()}
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    columns: dict[str, list] = {name: [] for name in ("obs", "next_obs", "action", "reward", "terminated", "truncated")}
    for _ in range(n_rows):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for name, value in zip(columns, (obs, next_obs, action, reward, terminated, truncated)):
            columns[name].append(value)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    _TRANSITIONS[(env_id, n_rows)] = {name: np.asarray(values) for name, values in columns.items()}
    return _TRANSITIONS[(env_id, n_rows)]


def fill_memory(model: ANQ, env_id: str, n_rows: int, seed: int = 0) -> None:
    """Append ``n_rows`` random-action transitions of ``env_id`` to the model's memory."""
    t = random_transitions(env_id, n_rows, seed)
    scaled = model.policy.scale_action(t["action"]).astype(np.float32)
    append = model.memory.append
    for i in range(n_rows):
        append(t["obs"][i : i + 1], t["next_obs"][i : i + 1], scaled[i : i + 1], t["reward"][i : i + 1],
               t["terminated"][i : i + 1], t["truncated"][i : i + 1])


def timed_learn(model, n_steps: int) -> float:
    tic = time.perf_counter()
    model.learn(n_steps, reset_num_timesteps=False)
    return n_steps / (time.perf_counter() - tic)


def recall_at_k(memory, queries: np.ndarray, k: int = 10, n_queries: int = 2000, seed: int = 0) -> float:
    """Recall@k of the memory's HNSW search against exact inner-product search, on sampled queries."""
    rng = np.random.default_rng(seed)
    sample = queries[rng.choice(len(queries), size=min(n_queries, len(queries)), replace=False)]
    keys = memory.index_keys
    exact = _exact_index(memory)
    _, exact_ids = exact.search(np.ascontiguousarray(sample, dtype=np.float32), k)
    found, _ = memory.search(sample, k)
    hits = [len(set(found[i]) & set(keys[exact_ids[i]])) for i in range(len(sample))]
    return float(np.mean(hits)) / k


def _exact_index(memory) -> faiss.IndexFlatIP:
    """Exact inner-product search over the rows the HNSW index holds, in its order."""
    vectors = memory.get(memory.index_keys, fields=("embedding",))["embedding"]
    exact = faiss.IndexFlatIP(vectors.shape[1])
    exact.add(vectors)
    return exact


def phase_recall(model: ANQ, k: int = 10, n_queries: int = 2000, seed: int = 0) -> float:
    """
    Recall@k of the learning phase's own neighbour search of s_t+1 (as ``train`` runs it: from the
    graph node of the row whose s_t it is, where there is one), against exact search, on sampled
    non-terminal rows.
    """
    memory = model.memory
    keys = memory.live_keys()
    rows = memory.get(keys, fields=("next_observation", "terminated"))
    next_rows = memory.next_state_positions(keys)
    rng = np.random.default_rng(seed)
    candidates = np.flatnonzero(~rows["terminated"])
    sample = rng.choice(candidates, size=min(n_queries, len(candidates)), replace=False)
    queries = model.policy.embed(rows["next_observation"][sample])
    entry_keys = np.where(next_rows[sample] >= 0, keys[np.maximum(next_rows[sample], 0)], -1)
    found = memory.search(queries, k, normalized=True, entry_keys=entry_keys)[0]
    _, exact_ids = _exact_index(memory).search(np.ascontiguousarray(queries), k)
    hits = [len(set(found[i]) & set(memory.index_keys[exact_ids[i]])) for i in range(len(sample))]
    return float(np.mean(hits)) / k


def learning_phase(env_id: str, n_rows: int, gradient_steps: int, seed: int = 0, **anq_kwargs) -> dict[str, float]:
    model = ANQ("MlpPolicy", env_id, buffer_size=n_rows, train_freq=10**9, gradient_steps=gradient_steps, seed=seed, **anq_kwargs)
    model.set_logger(_quiet_logger())
    fill_memory(model, env_id, n_rows, seed)
    tic = time.perf_counter()
    model.train(gradient_steps=gradient_steps, batch_size=model.batch_size)
    total = time.perf_counter() - tic
    values = dict(model.logger.name_to_value)
    rows = model.memory.get(model.memory.live_keys())
    result = {name: values[f"time/learn_{name}_s"] for name in ("encoder_update", "encode", "index", "search", "q_iteration")}
    result.update(total=total, q_iterations=values["train/q_iterations"], recall=phase_recall(model),
                  recall_plain=recall_at_k(model.memory, model.policy.embed(rows["next_observation"])))
    return result


def _quiet_logger():
    from stable_baselines3.common.logger import configure

    return configure(folder=None, format_strings=[])


def single_query_latency(env_id: str, n_rows: int, n_queries: int = 2000, seed: int = 0) -> dict[str, float]:
    model = ANQ("MlpPolicy", env_id, buffer_size=n_rows, train_freq=10**9, gradient_steps=0, seed=seed)
    model.set_logger(_quiet_logger())
    fill_memory(model, env_id, n_rows, seed)
    model.train(gradient_steps=0, batch_size=model.batch_size)
    memory = model.memory
    rows = memory.get(memory.live_keys()[-n_queries:])
    queries = model.policy.embed(rows["observation"])
    k = model.n_neighbors

    def median_us(fn) -> float:
        times = []
        for q in queries:
            q = q[None]
            tic = time.perf_counter()
            fn(q)
            times.append(time.perf_counter() - tic)
        return float(np.median(times) * 1e6)

    flat = _exact_index(memory)
    return {
        "memory.search (HNSW), unit-norm query as the policy passes it": median_us(lambda q: memory.search(q, k, normalized=True)),
        "memory.search (HNSW), normalising a copy of the query": median_us(lambda q: memory.search(q, k)),
        "faiss index.search (HNSW)": median_us(lambda q: memory.hnsw_index.faiss_index.search(q, k)),
        "exact flat search": median_us(lambda q: flat.search(q, k)),
        "policy.predict (embed + search + argmax)": median_us(lambda q: model.predict(rows["observation"][0], deterministic=True)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v4")
    parser.add_argument("--sizes", type=int, nargs="+", default=[50_000, 100_000, 500_000])
    parser.add_argument("--collect-rows", type=int, default=None, help="memory rows while collecting (default: largest size)")
    parser.add_argument("--collect-steps", type=int, default=5_000)
    parser.add_argument("--gradient-steps", type=int, default=100)
    parser.add_argument("--skip-baselines", action="store_true", help="leave out SAC and PPO")
    parser.add_argument("--threads", type=int, default=0, help="FAISS/torch threads (0: their defaults)")
    parser.add_argument("--paper-settings", action="store_true", help="also time the phase with efConstruction 40 (FAISS's default)")
    args = parser.parse_args()
    if args.threads:
        faiss.omp_set_num_threads(args.threads)
        th.set_num_threads(args.threads)
    collect_rows = args.collect_rows or max(args.sizes)
    print(f"FAISS threads {faiss.omp_get_max_threads()}, torch threads {th.get_num_threads()}")

    print(f"\n## Collection, {args.env}, {args.collect_steps} steps each, single env")
    print("| what | steps/s | ratio to raw env |\n|---|---:|---:|")
    raw = raw_env_steps_per_second(args.env, args.collect_steps)
    anq = ANQ("MlpPolicy", args.env, buffer_size=collect_rows + args.collect_steps, train_freq=10**9, gradient_steps=0, seed=0)
    anq.set_logger(_quiet_logger())
    fill_memory(anq, args.env, collect_rows)
    anq.train(gradient_steps=0, batch_size=anq.batch_size)  # index the memory
    anq_speed = timed_learn(anq, args.collect_steps)
    raw_again = raw_env_steps_per_second(args.env, args.collect_steps)  # the machine is noisy: bracket ANQ
    raw = (raw + raw_again) / 2
    rows = [("raw env, random actions", raw), (f"ANQ collecting, memory {collect_rows} rows", anq_speed)]
    if not args.skip_baselines:
        rows.append(("SB3 SAC (1 gradient step per env step)", timed_learn(SAC("MlpPolicy", args.env, learning_starts=100, seed=0), 500)))
        rows.append(("SB3 PPO (defaults)", timed_learn(PPO("MlpPolicy", args.env, seed=0), 4096)))
    for name, speed in rows:
        print(f"| {name} | {speed:.0f} | {speed / raw:.2f} |", flush=True)

    print(f"\n## One learning phase, {args.env}, {args.gradient_steps} encoder minibatches of {512}")
    print("recall@10: of the phase's own search of s_t+1 against exact search; in brackets, of a plain HNSW search")
    print("| rows | settings | encoder update s | encode s | index s | search s | q iteration s (sweeps) | total s | recall@10 |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    settings = {"defaults": {}}
    if args.paper_settings:
        settings["efConstruction 40"] = dict(replay_buffer_kwargs=dict(ef_construction=40))
    for size in args.sizes:
        for label, kwargs in settings.items():
            r = learning_phase(args.env, size, args.gradient_steps, **kwargs)
            print(f"| {size} | {label} | {r['encoder_update']:.2f} | {r['encode']:.2f} | {r['index']:.2f} | {r['search']:.2f} | "
                  f"{r['q_iteration']:.2f} ({r['q_iterations']:.0f}) | {r['total']:.2f} | {r['recall']:.3f} ({r['recall_plain']:.3f}) |",
                  flush=True)

    size = max(args.sizes)
    print(f"\n## Single query, {size} rows, k=10 (median over 2000 queries)")
    print("| call | median us |\n|---|---:|")
    for name, micros in single_query_latency(args.env, size).items():
        print(f"| {name} | {micros:.0f} |", flush=True)

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nPeak resident memory of this process: {peak:.0f} MiB")


if __name__ == "__main__":
    main()

"""Model files: size, save and load time, peak memory during load (file format 2, ``ANQ.save``).

    python -m benchmarks.file_size                        # Hopper-v4, memories of 100k and 500k rows, 2 threads
    python -m benchmarks.file_size --sizes 100000
    python -m benchmarks.file_size --models ~/anq-file-size-models     # keep the filled models for the next run

For each size, one model: its memory filled with random-action transitions of the env (with their
MuJoCo states, as ``store_sim_state`` keeps them), one learning phase (so the rows have embeddings and
the index exists), then 5% more rows appended, as at a checkpoint between two phases (the ring wraps:
the index holds rows no longer stored, and the newest rows have no embedding yet). It is saved with
``ANQ.save`` and the file is loaded in a fresh process (``ANQ.load``, FAISS and torch at ``--threads``,
after the imports), which reports its load time, its peak resident memory (the kernel's high-water
mark, ``VmHWM``) and the deterministic actions on 5,000 observations, compared with the saved model's.

A second table times apart what a load computes: re-embedding the rows, decoding the stored HNSW
graph, and, for comparison, rebuilding the graph from the vectors instead (deterministic, but slower
than the 15 s target on two contended cores); each says whether it gives the saved index byte for
byte. A third lists the largest arrays of the file.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
import zipfile
import zlib

import faiss
import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.speed import _quiet_logger
from sb3_anq import ANQ
from sb3_anq.common import save_util
from sb3_anq.memory import graph_codec
from sb3_anq.memory import HNSWIndex

LOAD = """
import json, sys, time, warnings
import faiss, numpy as np, torch
threads = int(sys.argv[2])
faiss.omp_set_num_threads(threads)
torch.set_num_threads(threads)
import torch._dynamo  # imported by the first torch optimizer (SB3 builds one in load): import time, seconds
from sb3_anq import ANQ
def peak_mib():  # VmHWM: ru_maxrss would count the parent's pages, copied at fork, before exec
    return int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1]) / 1024
before = peak_mib()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    tic = time.perf_counter()
    model = ANQ.load(sys.argv[1])
    seconds = time.perf_counter() - tic
peak = peak_mib()
np.save(sys.argv[4], model.predict(np.load(sys.argv[3]), deterministic=True)[0])
print(json.dumps(dict(load_s=seconds, peak_mib=peak, imports_mib=before,
                      warnings=[str(w.message) for w in caught if "differ" in str(w.message)])))
"""


def filled_model(env_id: str, n_rows: int, seed: int = 0) -> ANQ:
    """A model whose memory holds ``n_rows`` random-action transitions, one learning phase, then 5% more rows."""
    model = ANQ("MlpPolicy", env_id, buffer_size=n_rows, train_freq=10**9, seed=seed, store_sim_state=True)
    model.set_logger(_quiet_logger())
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    data = env.unwrapped.data
    append = model.memory.append

    def collect(n: int) -> None:
        nonlocal obs
        for _ in range(n):
            sim_state = np.concatenate([data.qpos, data.qvel])[None]
            action = env.action_space.sample()
            next_obs, reward, terminated, truncated, _ = env.step(action)
            append(obs[None], next_obs[None], model.policy.scale_action(action)[None], [reward], [terminated], [truncated],
                   sim_states=sim_state)
            obs = next_obs
            if terminated or truncated:
                obs, _ = env.reset()

    collect(n_rows)
    model.train(gradient_steps=model.gradient_steps, batch_size=model.batch_size)
    collect(n_rows // 20)
    return model


def cached_model(env_id: str, n_rows: int, folder: pathlib.Path | None) -> ANQ:
    """``filled_model``, kept in ``folder`` as a model file once built and loaded from it later (the same model)."""
    if folder is None:
        return filled_model(env_id, n_rows)
    path = folder / f"{env_id}-{n_rows}.zip"
    if path.exists():
        return ANQ.load(path)
    model = filled_model(env_id, n_rows)
    model.save(path)
    return model


def raw_member(npz: zipfile.ZipFile, info: zipfile.ZipInfo) -> bytes:
    data = npz.read(info)
    return zlib.decompress(data) if info.filename.endswith(".zlib") else data


def file_members(path: pathlib.Path, size: int, n: int = 8) -> list[str]:
    """Table rows: the ``n`` largest arrays of the memory in a model file (deflated, and as arrays), and SB3's part."""
    with zipfile.ZipFile(path) as archive:
        sb3 = sum(info.compress_size for info in archive.infolist() if not info.filename.startswith("anq_"))
        with zipfile.ZipFile(io.BytesIO(archive.read(save_util.MEMORY_MEMBER))) as npz:
            sizes = {info.filename.removesuffix(".zlib").removesuffix(".npy"): (info.file_size, len(raw_member(npz, info)))
                     for info in npz.infolist()}
    ranked = sorted(sizes.items(), key=lambda item: -item[1][0])
    rows = [f"| {size} | {name} | {stored / 1e6:.2f} | {raw / 1e6:.2f} |" for name, (stored, raw) in ranked[:n]]
    rest = [sizes for _, sizes in ranked[n:]]
    rows.append(f"| {size} | {len(rest)} others | {sum(s for s, _ in rest) / 1e6:.2f} | {sum(r for _, r in rest) / 1e6:.2f} |")
    return rows + [f"| {size} | SB3's members (policy, optimizer, data) | {sb3 / 1e6:.2f} | |"]


def load_in_subprocess(path: pathlib.Path, threads: int, observations: pathlib.Path) -> tuple[dict, np.ndarray]:
    actions = path.with_suffix(".actions.npy")
    out = subprocess.run([sys.executable, "-c", LOAD, str(path), str(threads), str(observations), str(actions)],
                         capture_output=True, text=True, check=True, env={**os.environ, "OMP_NUM_THREADS": str(threads)})
    return json.loads(out.stdout.strip().splitlines()[-1]), np.load(actions)


def timed(fn, *args) -> float:
    tic = time.perf_counter()
    fn(*args)
    return time.perf_counter() - tic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v4")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 500_000])
    parser.add_argument("--threads", type=int, default=2, help="FAISS and torch threads, here and in the loading process")
    parser.add_argument("--models", type=pathlib.Path, default=None,
                        help="folder to keep the filled models in (model files): a later run loads them instead of "
                             "filling them again, which takes most of a run (minutes at 500k rows)")
    args = parser.parse_args()
    faiss.omp_set_num_threads(args.threads)
    th.set_num_threads(args.threads)
    print(f"{args.env}, FAISS and torch threads {args.threads}")
    table = ["| rows | file MB | save s | load s | peak RSS during load MiB (after imports) | actions on 5,000 obs |",
             "|---:|---:|---:|---:|---:|---|"]
    members = ["| rows | member of anq_memory.npz | MB in the file | MB as arrays |", "|---:|---|---:|---:|"]
    parts = ["| rows | embed the rows s | decode the stored graph s | the index, byte for byte | rebuild the graph instead s | the index, byte for byte |",
             "|---:|---:|---:|---|---:|---|"]
    with tempfile.TemporaryDirectory() as folder:
        folder = pathlib.Path(folder)
        for size in args.sizes:
            model = cached_model(args.env, size, args.models)
            observations = folder / "observations.npy"
            rng = np.random.default_rng(0)
            rows = model.memory.get(rng.choice(model.memory.live_keys(), 5_000, replace=False), fields=("observation",))
            obs = rows["observation"] + rng.normal(scale=0.05, size=rows["observation"].shape).astype(np.float32)
            np.save(observations, obs)
            expected = model.predict(obs, deterministic=True)[0]
            path = folder / f"model-{size}.zip"
            save_s = timed(ANQ.save, model, path)
            loaded, actions = load_in_subprocess(path, args.threads, observations)
            same = "equal bit for bit" if np.array_equal(actions, expected) else "DIFFER"
            if loaded["warnings"]:
                same += f" (warned: {loaded['warnings']})"
            members.extend(file_members(path, size))
            table.append(f"| {size} | {path.stat().st_size / 1e6:.1f} | {save_s:.2f} | {loaded['load_s']:.2f} | "
                         f"{loaded['peak_mib']:.0f} ({loaded['imports_mib']:.0f}) | {same} |")
            print(table[-1], flush=True)
            memory = model.memory
            index = memory.hnsw_index
            serialized = index.serialize().tobytes()
            live_index_keys = memory.index_keys[memory.contains(memory.index_keys)]
            embed_s = timed(model.policy.embed, memory.get(live_index_keys, fields=("observation",))["observation"])
            vectors, graph = index.vectors(), index.graph()
            planes = graph_codec.encode_neighbors(graph["neighbors"], graph["offsets"])
            tic = time.perf_counter()
            decoded = HNSWIndex.from_graph(vectors, {**graph, "neighbors": graph_codec.decode_neighbors(planes, graph["offsets"])}, memory.ef_search)
            decode_s = time.perf_counter() - tic
            tic = time.perf_counter()
            rebuilt = HNSWIndex(vectors.shape[1], int(graph["build"][0]), memory.ef_search, int(graph["build"][1]))
            rebuilt.add(vectors)
            build_s = time.perf_counter() - tic
            same = ["yes" if other.serialize().tobytes() == serialized else "NO" for other in (decoded, rebuilt)]
            parts.append(f"| {size} | {embed_s:.2f} | {decode_s:.2f} | {same[0]} | {build_s:.2f} | {same[1]} |")
            del model, memory, index, serialized, vectors, graph, planes, decoded, rebuilt
    print("\n## Model files\n" + "\n".join(table))
    print(f"\n## What a load computes, timed apart ({args.threads} threads)\n" + "\n".join(parts))
    print("\n## The largest parts of a model file\n" + "\n".join(members))


if __name__ == "__main__":
    main()

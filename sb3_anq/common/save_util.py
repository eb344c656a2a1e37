"""ANQ's model file: SB3's zip plus the memory, its checksum and ANQ's state, written atomically.

The file is SB3's save file (``data``, ``policy.pth``, ...) with three more members:

- ``anq_memory.npz``: the memory, each value once (``encode_memory``: the rows, q values, the HNSW
  graph; the embeddings are computed again at load), a zip of deflated ``.npy`` arrays;
- ``anq_memory.sha256``: its SHA-256, checked at load;
- ``anq_state.json``: the file format version and the action space's RNG state.

(Not ``*.pth``: SB3 reads those as torch state dicts.) The layout, what is derived and how it is
checked: docs/file-format.md.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import io
import json
import os
import pathlib
import struct
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterator
from typing import Any

import faiss
import numpy as np
from gymnasium import spaces

from sb3_anq.memory import MEMORY_FORMAT_VERSION, EpisodeChains, HNSWIndex, KeyValueMemory

MEMORY_MEMBER = "anq_memory.npz"
CHECKSUM_MEMBER = "anq_memory.sha256"
STATE_MEMBER = "anq_state.json"
#: 2: the memory stores each value once (``encode_memory``), deflated. 1 (sb3-anq 0.1, 0.2): the memory's
#: ``state_dict`` whole (every column, the embeddings and the serialised index), uncompressed. Both load.
FILE_FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
#: zlib level of the memory's deflated arrays: their size is about the same at any level, 1 is the fastest.
COMPRESS_LEVEL = 1
#: Threads deflating (at save) and inflating (at load) the memory's arrays.
COMPRESS_THREADS = 2
#: ``format_version`` of the memory's arrays in file format 2 (``encode_memory``); in format 1 they are the
#: memory's ``state_dict`` (``MEMORY_FORMAT_VERSION`` 1).
MEMORY_LAYOUT_VERSION = 2
#: Rows the save re-embeds to check that the Sim-Encoder gives the stored embeddings again (spread
#: over the memory; more than ``NUMPY_MAX_BATCH``, so through the same torch path as the load's).
EMBEDDING_CHECK_ROWS = 8192

#: Settings of sb3-anq 0.1 (ANQ arguments) that measured no gain and were removed in 0.2 (docs/results.md, "Removed
#: levers"), with the value that means "off". A model saved with one of them on cannot be loaded.
REMOVED_SETTINGS = {
    "q_aggregation": "mean",
    "min_similarity": None,
    "unknown_value": "ignore",
    "neighbor_weighting": "uniform",
    "online_writes": False,
    "softmax_temperature": None,
    "search_from_successor": True,
}

#: The Sim-Encoder as the memory sees it: observations in, embeddings out.
Embed = Callable[[np.ndarray], np.ndarray]

_DAMAGED = "(truncated or corrupted?); it cannot be loaded: use an earlier copy of the model."


def memory_to_bytes(memory: KeyValueMemory | None, embed: Embed | None = None) -> bytes:
    """
    The memory in file format 2 (``encode_memory``) as a zip of ``.npy`` arrays, deflated
    (``<name>.npy.zlib``) but for the low bytes of floats (``<name>_low_bytes.npy``): in threads,
    which zlib lets run at once, not by zipfile, which would deflate one member after the other.
    Empty for no memory.
    """
    if memory is None:
        return b""
    with concurrent.futures.ThreadPoolExecutor(COMPRESS_THREADS) as pool:
        members = {}
        for name, array in encode_memory(memory, embed):
            deflate = not name.endswith(_STORED_SUFFIX)
            members[f"{name}.npy.zlib" if deflate else f"{name}.npy"] = pool.submit(_npy, array, deflate)
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w") as npz:
            for name, member in members.items():
                npz.writestr(name, member.result())
    return buffer.getvalue()


def read_memory_arrays(data: bytes) -> dict[str, np.ndarray]:
    """The arrays of ``memory_to_bytes``'s image (or of a format-1 file's ``.npz``), by name."""
    with zipfile.ZipFile(io.BytesIO(data)) as npz:
        members = {name: npz.read(name) for name in npz.namelist()}
    with concurrent.futures.ThreadPoolExecutor(COMPRESS_THREADS) as pool:
        arrays = pool.map(_read_npy, members.keys(), members.values())
        return {name.removesuffix(".zlib").removesuffix(".npy"): array for name, array in zip(members, arrays)}


def memory_from_bytes(memory: KeyValueMemory, data: bytes, embed: Embed | None = None) -> None:
    """Restore the memory from ``memory_to_bytes``'s image, or from a format-1 file's (the ``state_dict`` whole)."""
    arrays = read_memory_arrays(data)
    if int(arrays["format_version"]) == MEMORY_LAYOUT_VERSION:
        memory.load_state_dict(*decode_memory(arrays, embed))
    else:
        memory.load_state_dict(arrays)


def _npy(array: np.ndarray, deflate: bool) -> bytes:
    """
    The ``.npy`` image of ``array``, deflated or not. Byte streams (byte planes, the graph's kinds and
    ranks) with zlib's run-length strategy: on them it is faster than its default matching, and smaller.
    """
    member = io.BytesIO()
    np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
    if not deflate:
        return member.getvalue()
    strategy = zlib.Z_RLE if array.dtype == np.uint8 else zlib.Z_DEFAULT_STRATEGY
    deflate = zlib.compressobj(COMPRESS_LEVEL, zlib.DEFLATED, zlib.MAX_WBITS, 9, strategy)
    return deflate.compress(member.getbuffer()) + deflate.flush()


def _read_npy(name: str, data: bytes) -> np.ndarray:
    try:
        if name.endswith(".zlib"):
            data = zlib.decompress(data)
        return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)
    except zlib.error as error:
        raise ValueError(f"the memory's member {name} does not inflate: {error}") from None


def add_anq_members(
    sb3_zip: io.BytesIO, memory: KeyValueMemory | None, action_space: spaces.Space, embed: Embed | None = None
) -> bytes:
    """Append ANQ's members (the memory, its checksum, ANQ's state) to the zip SB3 wrote; returns the whole file."""
    memory_bytes = memory_to_bytes(memory, embed)
    state = {"format_version": FILE_FORMAT_VERSION, **rng_state(action_space)}
    with zipfile.ZipFile(sb3_zip, mode="a") as archive:
        archive.writestr(MEMORY_MEMBER, memory_bytes)
        archive.writestr(CHECKSUM_MEMBER, hashlib.sha256(memory_bytes).hexdigest())
        archive.writestr(STATE_MEMBER, json.dumps(state))
    return sb3_zip.getvalue()


def write_atomically(path: str | pathlib.Path | io.BufferedIOBase, data: bytes) -> None:
    """
    Write ``data`` to ``path`` (``.zip`` added where it has no suffix, as SB3 does) so that a crash
    or a kill leaves any previous file intact: a temporary file beside it (``.<name>.tmp-<pid>``)
    is filled and fsynced, then renamed over ``path``. A file object is written as it is.
    """
    if isinstance(path, io.BufferedIOBase):
        path.write(data)
        return
    path = pathlib.Path(path)
    if path.suffix == "":
        path = path.with_suffix(".zip")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
        _fsync_directory(path.parent)  # the rename itself survives a power cut too
    finally:
        if tmp.exists():
            tmp.unlink()


def read_model_file(path: str | pathlib.Path | io.BufferedIOBase) -> bytes:
    """The bytes of a model file (``.zip`` added where the path has none and only that exists)."""
    if isinstance(path, (io.BufferedIOBase, io.RawIOBase)) or hasattr(path, "read"):
        return path.read()  # type: ignore[union-attr]
    path = pathlib.Path(path)
    if not path.exists() and path.suffix != ".zip" and path.with_suffix(path.suffix + ".zip").exists():
        path = path.with_suffix(path.suffix + ".zip")
    if not path.exists():
        raise FileNotFoundError(f"no ANQ model at {path}")
    return path.read_bytes()


def read_anq_members(raw: bytes, path: Any) -> tuple[bytes, dict[str, Any]]:
    """
    ANQ's members of a model file, once the file is known to be whole: every member passes its
    zip CRC-32, the format version is this one's and the memory matches its SHA-256. Any failure
    is a ``ValueError`` that names the file and what is wrong with it.
    """
    if not _ends_with_its_directory(raw):
        raise ValueError(f"{path} is not an ANQ model file: not a readable zip archive {_DAMAGED}")
    try:
        archive = zipfile.ZipFile(io.BytesIO(raw))
    except Exception:  # zipfile raises several types on a damaged directory; any of them means the same
        raise ValueError(f"{path} is not an ANQ model file: not a readable zip archive {_DAMAGED}") from None
    with archive:
        missing = {MEMORY_MEMBER, CHECKSUM_MEMBER, STATE_MEMBER, "data"} - set(archive.namelist())
        if missing:
            raise ValueError(
                f"{path} is not an ANQ model file: it lacks {sorted(missing)} (a model of another algorithm, "
                "one saved by something other than ANQ.save, or a damaged file). Load it with the class that saved it."
            )
        try:
            bad_member = archive.testzip()  # reads every member: a flipped byte anywhere fails its CRC
            memory_bytes = archive.read(MEMORY_MEMBER)
            checksum = archive.read(CHECKSUM_MEMBER).decode().strip()
            state = json.loads(archive.read(STATE_MEMBER).decode())
        except Exception as error:  # zlib, zipfile, unicode, json: a damaged member can raise any of them
            raise ValueError(f"{path} is corrupted ({type(error).__name__}: {error}) {_DAMAGED}") from None
    if bad_member is not None:
        raise ValueError(f"{path} is corrupted: its member {bad_member!r} fails its CRC check {_DAMAGED}")
    if not isinstance(state, dict):
        raise ValueError(f"{path} is corrupted: {STATE_MEMBER} does not hold a JSON object {_DAMAGED}")
    version = state.get("format_version")
    if version not in READABLE_FORMAT_VERSIONS:
        raise ValueError(
            f"{path} was written in ANQ file format {version!r}; this sb3-anq reads formats "
            f"{', '.join(map(str, READABLE_FORMAT_VERSIONS))}. Load it with the sb3-anq version that saved it."
        )
    if hashlib.sha256(memory_bytes).hexdigest() != checksum:
        raise ValueError(f"{path} is corrupted: the memory does not match its SHA-256 checksum {_DAMAGED}")
    return memory_bytes, state


def _ends_with_its_directory(raw: bytes) -> bool:
    """
    Whether the zip's central directory ends where its end record begins, and that record where the
    file ends. A cut-off model file fails this; without the check zipfile may read a prefix of it as
    one of the zips nested inside (``policy.pth``, the memory's ``.npz``).
    """
    position = raw.rfind(b"PK\x05\x06", max(0, len(raw) - 22 - 65_535))
    if position < 0 or len(raw) - position < 22:
        return False
    directory_size, directory_offset, comment_length = struct.unpack("<IIH", raw[position + 12 : position + 22])
    if position + 22 + comment_length != len(raw):
        return False
    if 0xFFFFFFFF in (directory_size, directory_offset):  # zip64 (over 4 GiB): left to zipfile's checks
        return True
    return directory_offset + directory_size == position


def _fsync_directory(directory: pathlib.Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # e.g. Windows cannot open a directory: the rename is as durable as the OS makes it
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def refuse_removed_settings(attributes: dict[str, Any], path: Any) -> None:
    """
    A model of sb3-anq 0.1 loads unless it used a setting removed since (one not at its "off" value
    in ``REMOVED_SETTINGS``): then a ``ValueError`` names them. The removed attributes are dropped.
    """
    used = {name: attributes[name] for name in REMOVED_SETTINGS if attributes.get(name, REMOVED_SETTINGS[name]) != REMOVED_SETTINGS[name]}
    if used:
        raise ValueError(
            f"cannot load {path}: it was written by an older sb3-anq (0.1) with settings removed since "
            f"because they measured no gain: {used}. Load it with sb3-anq 0.1 (docs/results.md, 'Removed levers')."
        )
    for name in (*REMOVED_SETTINGS, "kernel_delta"):  # kernel_delta: inert unless neighbor_weighting was on
        attributes.pop(name, None)


# ---------------------------------------------------------------------- RNG states
def rng_state(action_space: spaces.Space) -> dict[str, Any]:
    """
    The action space's RNG state (the uniform random actions), as JSON. ANQ's own generators are
    attributes of the model, saved by SB3 with the rest; numpy's and torch's global states are the
    user's and are neither saved nor restored (files of sb3-anq 0.1 carry them: they are ignored).
    """
    space_rng = getattr(action_space, "_np_random", None)
    return {"action_space_rng": None if space_rng is None else json.loads(json.dumps(space_rng.bit_generator.state, default=int))}


def set_rng_state(state: dict[str, Any], action_space: spaces.Space) -> None:
    if state.get("action_space_rng") is not None:
        action_space.np_random.bit_generator.state = state["action_space_rng"]


# ---------------------------------------------------------------------- file format 2: the memory
# Each value once: what can be derived again at load bit for bit is left out.
_ROW_COLUMNS = ("terminated", "truncated", "episode_ids", "episode_steps", "env_indices", "has_embedding")
#: float32 columns, stored as byte planes (``_float_planes``).
_FLOAT_COLUMNS = ("observations", "actions", "rewards", "q_values")
#: Members of the memory's zip stored as they are, not deflated: the low bytes of floats, which do not deflate.
_STORED_SUFFIX = "_low_bytes"
_OTHERS = ("capacity", "obs_shape", "action_dim", "n_envs", "next_key", "next_episode_id", "added_timesteps", "hnsw",
           "env_episode_ids", "env_episode_steps")
#: int64 columns that mostly count up by one: stored as the differences of consecutive values, which deflate to little.
_COUNTING_COLUMNS = ("keys", "index_keys", "timesteps")


def encode_memory(memory: KeyValueMemory, embed: Embed | None = None) -> Iterator[tuple[str, np.ndarray]]:
    """
    The memory's arrays in file format 2 (docs/file-format.md), from its ``state_dict``, each
    yielded as soon as it is computed (``memory_to_bytes`` deflates it while the next is computed):

    - the float columns as byte planes (``_float_planes``); keys and timesteps as differences;
    - s_t+1 only where it is not s_t of the next row of its episode (``next_observation_derived``);
    - the simulator states XOR the observation columns they repeat;
    - the embeddings, or, where ``embed`` (the Sim-Encoder) gives them again on a sample of
      ``EMBEDDING_CHECK_ROWS`` rows, only their SHA-256 (checked when they are computed at load);
    - the HNSW graph (``_encode_neighbors``), over the embeddings and the vectors of the rows no longer
      stored (``index_vectors``).
    """
    state = memory.state_dict(serialize_index=False)
    index = memory.hnsw_index
    graph = None if index is None else _in_thread(_encode_graph, index)  # the longest part: beside the others
    yield "format_version", np.array(MEMORY_LAYOUT_VERSION)
    for name in _FLOAT_COLUMNS:
        yield from _float_planes(name, state[name])
    yield from ((f"{name}_steps", np.diff(state[name], prepend=0)) for name in _COUNTING_COLUMNS)
    yield from ((name, state[name]) for name in (*_OTHERS, *_ROW_COLUMNS))
    observations = state["observations"]
    derived = EpisodeChains(state["episode_ids"], state["episode_steps"]).next_state_rows(observations, state["next_observations"]) >= 0
    yield "next_observation_derived", derived
    yield from _float_planes("next_observations", state["next_observations"][~derived])
    if "sim_states" in state:  # mostly the observation again (MuJoCo's qpos, qvel)
        columns = _repeated_columns(state["sim_states"], _flat(observations))
        yield "sim_state_observation_column", columns
        yield "sim_states_xor_observation", _xor_columns(state["sim_states"], _flat(observations), columns)
    digest = None
    if "embeddings" in state:
        embeddings = _rows(state["embeddings"], np.flatnonzero(state["has_embedding"]))
        yield "embedding_dim", np.array(embeddings.shape[1])
        if embed is not None and _reproduces(embed, observations[state["has_embedding"]], embeddings):
            digest = _in_thread(_checksum, embeddings)  # beside the graph's encoding
        else:
            yield from _float_planes("embeddings", embeddings)
    if index is not None:
        vectors = index.vectors()
        # The vector of an indexed row still stored is its embedding (checked): only the others are kept.
        live = np.flatnonzero(memory.contains(state["index_keys"]))
        rows = np.searchsorted(state["keys"], state["index_keys"][live])
        from_row = np.zeros(len(vectors), dtype=bool)
        from_row[live] = state["has_embedding"][rows]
        stored, indexed = _rows(state["embeddings"], rows).view(np.uint32), _rows(vectors, live).view(np.uint32)
        if not np.array_equal(stored, indexed):
            from_row[live] &= (stored == indexed).all(axis=1)
        yield "index_vector_from_row", from_row
        yield from _float_planes("index_vectors", vectors[~from_row])
        yield from graph.result().items()
    if digest is not None:
        yield "embeddings_crc32", np.array(digest.result())


def decode_memory(arrays: dict[str, np.ndarray], embed: Embed | None = None) -> tuple[dict[str, np.ndarray], HNSWIndex | None]:
    """The memory's ``state_dict`` and its index again, from ``encode_memory``'s arrays."""
    state = {name: arrays[name] for name in (*_OTHERS, *_ROW_COLUMNS)}
    state["format_version"] = np.array(MEMORY_FORMAT_VERSION)
    state.update({name: np.cumsum(arrays[f"{name}_steps"], dtype=np.int64) for name in _COUNTING_COLUMNS})
    obs_shape = tuple(int(x) for x in arrays["obs_shape"])
    state["observations"] = observations = _float_column(arrays, "observations", obs_shape)
    state["actions"] = _float_column(arrays, "actions", (int(arrays["action_dim"]),))
    state["rewards"], state["q_values"] = _float_column(arrays, "rewards", ()), _float_column(arrays, "q_values", ())
    derived = np.asarray(arrays["next_observation_derived"], dtype=bool)
    successors = EpisodeChains(arrays["episode_ids"], arrays["episode_steps"]).successors
    if len(derived) != len(observations) or (successors[derived] < 0).any():
        raise ValueError("saved memory is inconsistent: an s_t+1 is left to a next row of its episode that it does not hold.")
    state["next_observations"] = next_observations = np.empty_like(observations)
    next_observations[~derived] = _float_column(arrays, "next_observations", obs_shape)
    next_observations[derived] = observations[successors[derived]]
    if "sim_states_xor_observation" in arrays:
        bits = np.asarray(arrays["sim_states_xor_observation"], dtype=np.uint32)
        state["sim_states"] = _xor_columns(bits.view(np.float32), _flat(observations), arrays["sim_state_observation_column"]).view(np.float32)
    has_embedding = np.asarray(arrays["has_embedding"], dtype=bool)
    digest = None
    if "embedding_dim" in arrays:
        dim = int(arrays["embedding_dim"])
        if "embeddings_high_bytes" in arrays:
            embeddings = _float_column(arrays, "embeddings", (dim,))
        elif embed is None:
            raise ValueError("the saved memory's embeddings are left to the Sim-Encoder: load it with ANQ.load.")
        else:
            embeddings = _unit_norm(embed(observations[has_embedding]))
            digest = _in_thread(_checksum, embeddings)  # beside the graph's decoding
        state["embeddings"] = np.zeros((len(observations), dim), dtype=np.float32)
        state["embeddings"][has_embedding] = embeddings
    index = _decode_index(arrays, state) if "index_neighbor_kinds" in arrays else None
    if digest is not None and digest.result() != int(arrays["embeddings_crc32"]):
        warnings.warn(
            "the embeddings the Sim-Encoder computes here differ from those saved, in some bits (float "
            "rounding of another CPU, thread count or torch version): the memory holds those computed "
            "here, so the policy may differ from the saved one in rare choices, and resumed training is "
            "not bit-exact. The rest of the memory is as saved. To move a model between devices exactly, "
            "save it with ANQ.save(path, store_embeddings=True).",
            stacklevel=4,
        )
    return state, index


def _decode_index(arrays: dict[str, np.ndarray], state: dict[str, np.ndarray]) -> HNSWIndex:
    """The HNSW index of ``encode_memory``'s arrays, over the embeddings of ``state`` (decoded) and the stored vectors."""
    index_keys = state["index_keys"]
    from_row = np.asarray(arrays["index_vector_from_row"], dtype=bool)
    if len(from_row) != len(index_keys) or (from_row.any() and "embeddings" not in state):
        raise ValueError(f"saved memory is inconsistent: {len(index_keys)} index keys, {len(from_row)} index rows.")
    dim = int(arrays["embedding_dim"]) if "embedding_dim" in arrays else arrays["index_vectors_high_bytes"].shape[1]
    vectors = np.empty((len(index_keys), dim), dtype=np.float32)
    vectors[~from_row] = _float_column(arrays, "index_vectors", (dim,))
    vectors[from_row] = state["embeddings"][np.searchsorted(state["keys"], index_keys[from_row])]
    offsets = np.concatenate([[0], np.cumsum(arrays["index_list_lengths"])]).astype(np.uint64)
    streams = {name: arrays[f"index_neighbor_{name}"] for name in ("kinds", "ids", "ranks")}
    graph = {"levels": np.asarray(arrays["index_levels"], dtype=np.int32), "offsets": offsets,
             "neighbors": _decode_neighbors(streams, offsets), "entry": arrays["index_entry"], "build": arrays["index_build"]}
    return HNSWIndex.from_graph(vectors, graph, int(arrays["hnsw"][1]))


def _encode_graph(index: HNSWIndex) -> dict[str, np.ndarray]:
    graph = index.graph()
    arrays = {"index_levels": graph["levels"], "index_list_lengths": np.diff(graph["offsets"]).astype(np.int32),
              "index_entry": graph["entry"], "index_build": graph["build"]}
    arrays.update({f"index_neighbor_{name}": stream for name, stream in _encode_neighbors(graph["neighbors"], graph["offsets"]).items()})
    return arrays


def _encode_neighbors(neighbors: np.ndarray, offsets: np.ndarray) -> dict[str, np.ndarray]:
    """
    The graph's neighbour lists (node ``i``'s at ``offsets[i]:offsets[i+1]``, ``-1`` where not full)
    in three streams, in list order (the search visits a list in its order). Each slot has a kind
    (2 bits): 0 ``-1``; 1 an id ``e >= i``, stored as ``e - i``; 2 an id ``e < i``, stored as
    ``i - e - 1``; 3 an id ``e < i`` whose own list holds ``i`` (most links go both ways), stored as
    its rank among the kind-1 links into ``i``: a few bits where an id takes 19 at 500k nodes.
    """
    owner = _owners(offsets)
    delta = neighbors - owner
    up, down = delta >= 0, (neighbors >= 0) & (delta < 0)
    keys, starts = _links_up(neighbors, owner, up, len(offsets) - 1)
    kinds = up.view(np.uint8) | (down.view(np.uint8) << 1)
    down = np.flatnonzero(down)
    wanted = owner[down].astype(np.int64) * len(starts) + neighbors[down]  # the link e -> i making i -> e two-way
    positions = np.searchsorted(keys, wanted)
    two_way = keys[np.minimum(positions, len(keys) - 1)] == wanted if len(keys) else np.zeros(len(down), dtype=bool)
    kinds[down[two_way]] = 3
    ids = np.where(up, delta, ~delta)[(kinds == 1) | (kinds == 2)]  # ~delta = i - e - 1
    ranks = positions[two_way] - starts[owner[down[two_way]]]
    packed = np.zeros(-(-len(kinds) // 4) * 4, dtype=np.uint8)
    packed[: len(kinds)] = kinds
    packed = packed.reshape(-1, 4) << np.array([0, 2, 4, 6], dtype=np.uint8)
    return {"ids": _to_planes(ids.astype(np.uint32)), "kinds": np.bitwise_or.reduce(packed, axis=1),
            "ranks": ranks.astype(np.min_scalar_type(ranks.max(initial=0)))}


def _decode_neighbors(streams: dict[str, np.ndarray], offsets: np.ndarray) -> np.ndarray:
    n_slots = int(offsets[-1])
    packed = np.asarray(streams["kinds"], dtype=np.uint8)
    kinds = ((packed[:, None] >> np.array([0, 2, 4, 6], dtype=np.uint8)) & 3).reshape(-1)[:n_slots]
    ids, ranks = _from_planes(streams["ids"], (), np.int32), np.asarray(streams["ranks"], dtype=np.int64)
    counts = np.bincount(kinds, minlength=4)
    if len(kinds) != n_slots or len(ids) != counts[1] + counts[2] or len(ranks) != counts[3]:
        raise ValueError(f"saved memory is inconsistent: its graph's neighbour lists do not fit {n_slots} slots.")
    owner = _owners(offsets)
    neighbors = np.full(n_slots, -1, dtype=np.int32)
    stored = (kinds == 1) | (kinds == 2)
    neighbors[stored] = owner[stored] + np.where(kinds[stored] == 1, ids, ~ids)
    keys, starts = _links_up(neighbors, owner, kinds == 1, len(offsets) - 1)
    two_way = np.flatnonzero(kinds == 3)
    positions = starts[owner[two_way]] + ranks
    if len(two_way) and positions.max() >= len(keys):
        raise ValueError("saved memory is inconsistent: its graph refers to links it does not hold.")
    neighbors[two_way] = keys[positions] % len(starts)
    return neighbors


def _rows(array: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``array[positions]``: a view, not a copy, where the positions are consecutive (no row forgotten)."""
    if len(positions) and positions[-1] - positions[0] + 1 == len(positions):
        return array[positions[0] : positions[-1] + 1]
    return array[positions]


def _in_thread(function: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
    """``function(*args)`` in a thread of its own: hashlib and zlib let it run beside numpy's work."""
    pool = concurrent.futures.ThreadPoolExecutor(1)
    future = pool.submit(function, *args)
    pool.shutdown(wait=False)
    return future


def _owners(offsets: np.ndarray) -> np.ndarray:
    """The node whose list each slot is in."""
    return np.repeat(np.arange(len(offsets) - 1, dtype=np.int32), np.diff(offsets).astype(np.int64))


def _links_up(neighbors: np.ndarray, owner: np.ndarray, up: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """
    The sorted keys ``e * n + i`` of the links ``i -> e`` of the slots ``up`` (with repeats: a node
    may list a neighbour at two levels), and where the links into each node start among them.
    """
    keys = np.sort(neighbors[up].astype(np.int64) * n + owner[up])
    return keys, np.searchsorted(keys, np.arange(n, dtype=np.int64) * n)


def _to_planes(array: np.ndarray) -> np.ndarray:
    """
    The bytes of an ``(n, ...)`` array as ``(itemsize, columns, n)`` planes: byte k of every value of a
    column together. The high bytes of floats (sign, exponent) and of small ids repeat and deflate
    well; values in their native order deflate by a few percent only.
    """
    array = np.ascontiguousarray(array)
    columns = int(np.prod(array.shape[1:], dtype=np.int64))
    return np.ascontiguousarray(array.reshape(len(array), columns, 1).view(np.uint8).transpose(2, 1, 0))


def _float_planes(name: str, array: np.ndarray) -> Iterator[tuple[str, np.ndarray]]:
    """
    A float32 column as byte planes in two arrays: the high byte (sign, exponent, the top mantissa
    bit), which deflates to a fraction, and the three low bytes, which do not and are stored as they
    are (``_STORED_SUFFIX``): deflating them would cost most of the save's deflate time for 2%.
    """
    planes = _to_planes(array)
    yield f"{name}_high_bytes", planes[-1:]
    yield f"{name}{_STORED_SUFFIX}", planes[:-1]


def _float_column(arrays: dict[str, np.ndarray], name: str, shape: tuple[int, ...]) -> np.ndarray:
    """The ``(n, *shape)`` float32 column ``_float_planes`` stored as ``name``."""
    return _from_planes(np.concatenate([arrays[f"{name}{_STORED_SUFFIX}"], arrays[f"{name}_high_bytes"]]), shape)


def _from_planes(planes: np.ndarray, shape: tuple[int, ...], dtype: Any = np.float32) -> np.ndarray:
    """The ``(n, *shape)`` array ``_to_planes`` gave ``planes`` from."""
    planes = np.asarray(planes, dtype=np.uint8)
    if planes.ndim != 3 or planes.shape[0] != np.dtype(dtype).itemsize:
        raise ValueError(f"saved memory is inconsistent: byte planes of shape {planes.shape}.")
    return np.ascontiguousarray(planes.transpose(2, 1, 0)).view(dtype).reshape(planes.shape[2], *shape)


def _reproduces(embed: Embed, observations: np.ndarray, embeddings: np.ndarray) -> bool:
    """Whether ``embed`` gives ``embeddings`` again bit for bit on ``EMBEDDING_CHECK_ROWS`` rows spread over them."""
    sample = np.unique(np.linspace(0, len(observations) - 1, min(len(observations), EMBEDDING_CHECK_ROWS)).astype(np.int64))
    return np.array_equal(_unit_norm(embed(observations[sample])).view(np.uint32), embeddings[sample].view(np.uint32))


def _unit_norm(embeddings: np.ndarray) -> np.ndarray:
    """L2-normalised as ``set_embeddings`` stores them (FAISS's normalisation, the same rounding)."""
    embeddings = np.ascontiguousarray(embeddings, dtype=np.float32)
    faiss.normalize_L2(embeddings)
    return embeddings


def _flat(observations: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(observations, dtype=np.float32).reshape(len(observations), int(np.prod(observations.shape[1:])))


def _repeated_columns(sim_states: np.ndarray, observations: np.ndarray) -> np.ndarray:
    """For each simulator-state column, the observation column it equals in most rows (of the first 1,000), or -1."""
    sims, obs = sim_states[:1000], observations[:1000]
    if len(sims) == 0:
        return np.full(sim_states.shape[1], -1, dtype=np.int64)
    equal = (sims[:, :, None] == obs[:, None, :]).mean(axis=0)
    best = equal.argmax(axis=1)
    return np.where(equal[np.arange(len(best)), best] > 0.5, best, -1)


def _xor_columns(sim_states: np.ndarray, observations: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """
    The bits of ``sim_states``, XOR those of observation column ``columns[j]`` where that is >= 0: zeros
    where the state repeats the observation, which deflate stores in next to nothing. Its own inverse.
    """
    bits = np.array(sim_states, dtype=np.float32).view(np.uint32)
    mapped = np.flatnonzero(columns >= 0)
    bits[:, mapped] ^= observations.view(np.uint32)[:, columns[mapped]]
    return bits


def _checksum(array: np.ndarray) -> int:
    """CRC-32 of the array's bytes: it says whether the embeddings computed at load are the saved ones
    (a check of float rounding, not of tampering: the SHA-256 of the whole memory is that), 8x faster
    than a SHA-256 over 128 MB."""
    return zlib.crc32(np.ascontiguousarray(array).data)

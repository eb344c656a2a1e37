"""
The memory as one file image: a zip of ``.npy`` arrays (``codec.encode_memory``'s), deflated in
threads (``memory_to_bytes``), and read back with bounds (``read_memory_arrays``, ``memory_limits``):
no array inflates past what a memory of the loading model's size can hold, none past the size its
header declares. ``memory_from_bytes`` restores a memory from it; whatever does not fit is a
``ValueError`` saying what. The model file that carries it is ``sb3_anq.common.save_util``'s.
"""

from __future__ import annotations

import concurrent.futures
import io
import math
import struct
import threading
import zipfile
import zlib
from collections.abc import Callable

import numpy as np

from sb3_anq.memory.codec import (
    MEMORY_LAYOUT_VERSION,
    Embed,
    decode_memory,
    encode_memory,
)
from sb3_anq.memory.planes import STORED_SUFFIX
from sb3_anq.memory.storage import KeyValueMemory

#: zlib level of the memory's deflated arrays: their size is about the same at any level, 1 is the fastest.
COMPRESS_LEVEL = 1
#: Threads deflating (at save) and inflating (at load) the memory's arrays.
COMPRESS_THREADS = 2


def memory_to_bytes(memory: KeyValueMemory | None, embed: Embed | None = None) -> bytes:
    """
    The memory (``encode_memory``) as a zip of ``.npy`` arrays, deflated (``<name>.npy.zlib``) but for
    the low bytes of floats (``<name>_low_bytes.npy``): in threads, which zlib lets run at once, not by
    zipfile, which would deflate one member after the other. Empty for no memory.
    """
    if memory is None:
        return b""
    with concurrent.futures.ThreadPoolExecutor(COMPRESS_THREADS) as pool:
        members = {}
        for name, array in encode_memory(memory, embed):
            deflate = not name.endswith(STORED_SUFFIX)
            members[f"{name}.npy.zlib" if deflate else f"{name}.npy"] = pool.submit(_npy, array, deflate)
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w") as npz:
            for name, member in members.items():
                npz.writestr(name, member.result())
    return buffer.getvalue()


def read_memory_arrays(data: bytes, limits: Callable[[str], int] | None = None) -> dict[str, np.ndarray]:
    """
    The arrays of ``memory_to_bytes``'s image, by name. ``limits(name)`` is the most bytes the array
    ``name`` may hold (``memory_limits``): one larger is refused from its ``.npy`` header, before it
    is inflated, and none inflates past the size its header declares. A ``ValueError`` names the array.
    """
    try:
        npz = zipfile.ZipFile(io.BytesIO(data))
    except Exception:  # zipfile raises several types on a damaged directory; any of them means the same
        raise ValueError("it is not a zip of arrays") from None
    with npz:
        infos = npz.infolist()
        refuse_repeated_names(infos)
        for info in infos:
            if info.compress_type != zipfile.ZIP_STORED or info.file_size != info.compress_size:
                raise ValueError(f"its array {info.filename} is compressed by the zip or declares another size than it holds")
        try:
            members = {info.filename: npz.read(info) for info in infos}
        except Exception as error:
            raise ValueError(f"it is not a readable zip of arrays ({type(error).__name__}: {error})") from None
    with concurrent.futures.ThreadPoolExecutor(COMPRESS_THREADS) as pool:
        arrays = pool.map(lambda name, image: _read_npy(name, image, limits), members.keys(), members.values())
        return {name.removesuffix(".zlib").removesuffix(".npy"): array for name, array in zip(members, arrays)}


def memory_from_bytes(memory: KeyValueMemory, data: bytes, embed: Embed | None = None) -> None:
    """
    Restore the (new, empty) memory from ``memory_to_bytes``'s image. Whatever does not fit, from a
    damaged array to one larger than ``memory`` can hold, is a ``ValueError`` that says what.
    """
    arrays = read_memory_arrays(data, memory_limits(memory, embed))
    version = arrays.get("format_version")
    if version is None or version.shape != () or version.dtype.kind not in "iu" or int(version) != MEMORY_LAYOUT_VERSION:
        found = "none" if version is None else int(version) if version.shape == () and version.dtype.kind in "iu" else version.shape
        raise ValueError(f"its arrays are of layout {found}; this sb3-anq reads layout {MEMORY_LAYOUT_VERSION}")
    try:
        memory.load_state_dict(*decode_memory(arrays, embed))
    except ValueError:
        raise
    except KeyError as error:
        raise ValueError(f"it lacks the array {error}") from None
    except Exception as error:  # numpy's and FAISS's errors on arrays of the wrong shape or type
        raise ValueError(f"its arrays do not fit together ({type(error).__name__}: {error})") from None


def memory_limits(memory: KeyValueMemory, embed: Embed | None = None) -> Callable[[str], int]:
    """
    The most bytes each array of ``encode_memory`` may hold in a file loaded into ``memory`` (empty):
    what a memory of its capacity, observation, action and simulator-state widths and HNSW ``M``
    needs, so that no member inflates past what the model itself holds. The embedding width is
    ``embed``'s (up to ``_MAX_WIDTH`` without it).
    """
    state = memory.state_dict(serialize_index=False)
    capacity, m = int(state["capacity"]), int(state["hnsw"][0])
    obs = int(np.prod(state["obs_shape"], dtype=np.int64))
    sims = state["sim_states"].shape[1] if "sim_states" in state else max(64, 4 * obs)
    width = _MAX_WIDTH if embed is None else int(np.shape(embed(np.zeros((1, *state["obs_shape"]), np.float32)))[-1])
    # FAISS's HNSW draws a node's level with probability exp(-level ln M); it stops at 1e-9.
    slots = m * (2 + math.ceil(-math.log(1e-9) / math.log(max(m, 2))))
    row_bytes = {"observations": 4 * obs, "next_observations": 4 * obs, "actions": 4 * int(state["action_dim"]),
                 "rewards": 4, "q_values": 4, "embeddings": 4 * width, "index_vectors": 4 * width,
                 "sim_states_xor_observation": 4 * sims, "index_neighbor_ids": 4 * slots,
                 "index_neighbor_kinds": slots, "index_neighbor_ranks": 8 * slots}

    def limit(name: str) -> int:
        column = name.removesuffix("_high_bytes").removesuffix(STORED_SUFFIX)
        if column in row_bytes:
            return capacity * row_bytes[column]
        if name in _ROW_ARRAYS:
            return capacity * 8
        if name in _SMALL_ARRAYS:
            return _SMALL_ARRAY_BYTES
        raise ValueError(f"it holds an array {name!r} that memory layout {MEMORY_LAYOUT_VERSION} does not have")

    return limit


#: Arrays of at most one 8-byte value a row; the others of ``encode_memory`` are one value or one a column or env.
_ROW_ARRAYS = ("terminated", "truncated", "episode_ids", "episode_steps", "env_indices", "has_embedding", "keys_steps",
               "index_keys_steps", "timesteps_steps", "next_observation_derived", "index_vector_from_row",
               "index_levels", "index_list_lengths")
_SMALL_ARRAYS = ("format_version", "capacity", "obs_shape", "action_dim", "n_envs", "next_key", "next_episode_id",
                 "added_timesteps", "hnsw", "env_episode_ids", "env_episode_steps", "sim_state_observation_column",
                 "embedding_dim", "index_entry", "index_build", "embeddings_crc32")
_SMALL_ARRAY_BYTES = 2**20
#: The widest embedding ``memory_limits`` admits when it is not told the Sim-Encoder's.
_MAX_WIDTH = 4096
#: The most an ``.npy`` header may take (numpy's own reading limit).
_NPY_HEADER_MAX = 10_000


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


def _read_npy(name: str, data: bytes, limits: Callable[[str], int] | None) -> np.ndarray:
    """
    The array of the member ``name``: its ``.npy`` header first (inflated alone, where deflated), then
    its data, inflated to the size the header declares and no further, once that size is within
    ``limits``. A ``ValueError`` names the member.
    """
    limit = None if limits is None else limits(name.removesuffix(".zlib").removesuffix(".npy"))
    inflate = zlib.decompressobj() if name.endswith(".zlib") else None
    try:
        # the header deflates to no more than itself and a block's few bytes: only the file's start is read
        head = data[:_NPY_HEADER_MAX] if inflate is None else inflate.decompress(data[: _NPY_HEADER_MAX + 64], _NPY_HEADER_MAX)
        header = io.BytesIO(head)
        version = np.lib.format.read_magic(header)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        with _NPY_HEADER_LOCK:  # numpy parses the header with ast, which CPython 3.11 cannot run in two threads at once
            shape, _, dtype = read_header(header)
        if dtype.hasobject or min(shape, default=0) < 0:
            raise ValueError(f"its header declares a shape {shape} of {dtype}")
        array_bytes = math.prod(shape) * dtype.itemsize
        if limit is not None and array_bytes > limit:
            raise ValueError(f"its header declares {array_bytes:,} bytes, more than the {limit:,} a memory of this "
                             "model's size can hold (a damaged file, or one saved with a larger buffer_size: load "
                             "it with a buffer_size at least as large as when it was saved)")
        size = header.tell() + array_bytes
        image = data
        if inflate is not None:  # again from the start, in one piece: no copy joining the header to the rest
            inflate = zlib.decompressobj()
            image = inflate.decompress(data, size + 1)
            if not inflate.eof or inflate.unconsumed_tail or inflate.unused_data:
                raise ValueError(f"it inflates past the {size:,} bytes its header declares, or is cut short")
        if len(image) != size:
            raise ValueError(f"it holds {len(image):,} bytes where its header declares {size:,}")
        with _NPY_HEADER_LOCK:
            return np.lib.format.read_array(io.BytesIO(image), allow_pickle=False)
    except (ValueError, TypeError, zlib.error, EOFError, struct.error) as error:  # numpy's header parsing, zlib
        raise ValueError(f"its array {name}: {error}") from None


#: ``ast.parse`` (numpy's .npy header parsing) is not thread-safe in CPython 3.11 ("AST constructor
#: recursion depth mismatch"): the memory's arrays are decoded beside the graph's thread.
_NPY_HEADER_LOCK = threading.Lock()


def refuse_repeated_names(infos: list[zipfile.ZipInfo]) -> None:
    """A ``ValueError`` naming the first member name a zip holds more than once."""
    names = [info.filename for info in infos]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"its member {repeated[0]!r} appears {names.count(repeated[0])} times")

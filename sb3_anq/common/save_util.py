"""ANQ's model file: SB3's zip plus the memory, its checksum and ANQ's state, written atomically.

The file is SB3's save file (``data``, ``policy.pth``, ...) with three more members:

- ``anq_memory.npz``: the memory, each value once (``encode_memory``: the rows, q values, the HNSW
  graph; the embeddings are computed again at load), a zip of ``.npy`` arrays, most of them deflated;
- ``anq_memory.sha256``: its SHA-256, checked at load;
- ``anq_state.json``: the file format version and the action space's RNG state.

(Not ``*.pth``: SB3 reads those as torch state dicts.) One format is read: ``FILE_FORMAT_VERSION``.
The checks at load (``read_anq_members``, ``load_memory``) turn every file that cannot be loaded
into one ``ValueError`` naming the file and the member at fault, and inflate nothing past the size a
memory of the model's ``buffer_size`` can need. They catch accidents (a truncated copy, a flipped
bit), not tampering: whoever edits a file can recompute its checksums, and SB3's members are pickled,
so a model file must come from a trusted source. The layout and the checks: docs/file-format.md.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import errno
import glob
import hashlib
import io
import json
import math
import os
import pathlib
import stat
import struct
import threading
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterator
from typing import Any

import faiss
import numpy as np
import torch as th
from gymnasium import spaces

from sb3_anq.memory import MEMORY_FORMAT_VERSION, EpisodeChains, HNSWIndex, KeyValueMemory
from sb3_anq.memory.index import check_graph
from sb3_anq.memory.storage import check_hnsw_settings, check_saved_keys

MEMORY_MEMBER = "anq_memory.npz"
POLICY_MEMBER = "policy.pth"
CHECKSUM_MEMBER = "anq_memory.sha256"
STATE_MEMBER = "anq_state.json"
#: The one format this version writes and reads (docs/file-format.md).
FILE_FORMAT_VERSION = 2
#: zlib level of the memory's deflated arrays: their size is about the same at any level, 1 is the fastest.
COMPRESS_LEVEL = 1
#: Threads deflating (at save) and inflating (at load) the memory's arrays.
COMPRESS_THREADS = 2
#: ``format_version`` of the memory's arrays (``encode_memory``), the first array of ``anq_memory.npz``.
MEMORY_LAYOUT_VERSION = 2
#: Rows the save re-embeds to check that the Sim-Encoder gives the stored embeddings again (spread
#: over the memory; more than ``NUMPY_MAX_BATCH``, so through the same torch path as the load's).
EMBEDDING_CHECK_ROWS = 8192
#: The most a member of SB3's that the zip compressed may inflate to (ANQ.save and SB3 store every
#: member as it is, so only a re-zipped or crafted file has one): far above any Sim-Encoder's weights.
SB3_MEMBER_MAX_BYTES = 256 * 2**20
#: The members a model file cannot do without.
REQUIRED_MEMBERS = ("data", "policy.pth", "policy.optimizer.pth", MEMORY_MEMBER, CHECKSUM_MEMBER, STATE_MEMBER)

#: The Sim-Encoder as the memory sees it: observations in, embeddings out.
Embed = Callable[[np.ndarray], np.ndarray]

_DAMAGED = "(truncated or corrupted?); it cannot be loaded: use an earlier copy of the model."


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
            deflate = not name.endswith(_STORED_SUFFIX)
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
        _refuse_repeated_names(infos)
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
        raise ValueError(f"its arrays are of layout {found}; file format {FILE_FORMAT_VERSION} has layout {MEMORY_LAYOUT_VERSION}")
    try:
        memory.load_state_dict(*decode_memory(arrays, embed))
    except ValueError:
        raise
    except KeyError as error:
        raise ValueError(f"it lacks the array {error}") from None
    except Exception as error:  # numpy's and FAISS's errors on arrays of the wrong shape or type
        raise ValueError(f"its arrays do not fit together ({type(error).__name__}: {error})") from None


def load_memory(memory: KeyValueMemory, data: bytes, embed: Embed | None, path: Any) -> None:
    """``memory_from_bytes`` for ``ANQ.load``: a failure is a ``ValueError`` naming the file and the member."""
    try:
        memory_from_bytes(memory, data, embed)
    except ValueError as error:
        raise ValueError(f"cannot load {path}: its memory ({MEMORY_MEMBER}) is damaged or does not fit this model: {error}") from None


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
        column = name.removesuffix("_high_bytes").removesuffix(_STORED_SUFFIX)
        if column in row_bytes:
            return capacity * row_bytes[column]
        if name in _ROW_ARRAYS:
            return capacity * 8
        if name in _SMALL_ARRAYS:
            return _SMALL_ARRAY_BYTES
        raise ValueError(f"it holds an array {name!r} that file format {FILE_FORMAT_VERSION} does not have")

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


def add_anq_members(
    sb3_zip: io.BytesIO, memory: KeyValueMemory | None, action_space: spaces.Space, embed: Embed | None = None
) -> bytes:
    """Append ANQ's members (the memory, its checksum, ANQ's state) to the zip SB3 wrote; returns the whole file."""
    memory_bytes = memory_to_bytes(memory, embed)
    with zipfile.ZipFile(sb3_zip, mode="r") as archive:
        policy = archive.read(POLICY_MEMBER)
    # The Sim-Encoder the memory's embeddings come from: a policy.pth of another model is told apart at load.
    state = {"format_version": FILE_FORMAT_VERSION, **rng_state(action_space), "policy_sha256": hashlib.sha256(policy).hexdigest()}
    with zipfile.ZipFile(sb3_zip, mode="a") as archive:
        archive.writestr(MEMORY_MEMBER, memory_bytes)
        archive.writestr(CHECKSUM_MEMBER, hashlib.sha256(memory_bytes).hexdigest())
        archive.writestr(STATE_MEMBER, json.dumps(state))
    return sb3_zip.getvalue()


def write_atomically(path: str | pathlib.Path | io.BufferedIOBase, data: bytes) -> None:
    """
    Write ``data`` to ``path`` (``.zip`` added where it has no suffix, as SB3 does) so that a crash
    or a kill leaves any previous file intact: a temporary file beside it (``temporary_name``) is
    filled and fsynced, then renamed over ``path``. Temporary files of ``path`` that processes no
    longer running left (killed during a save) are removed first. A symbolic link is followed: the
    file it points to is written, the link stays. Only a regular file that can be written is
    replaced: a read-only file, a FIFO, a device or a directory at ``path`` is an ``OSError`` naming
    it. A failed write (a full disk, a directory that cannot be written) is an ``OSError`` naming
    ``path``, and leaves no temporary file. A file object is written as it is.
    """
    if isinstance(path, io.BufferedIOBase):
        path.write(data)
        return
    path = pathlib.Path(path)
    if path.suffix == "":
        path = path.with_suffix(".zip")
    if path.is_symlink():
        path = pathlib.Path(os.path.realpath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    _check_replaceable(path)
    remove_stale_temporary_files(path)
    tmp = path.with_name(temporary_name(path.name, os.getpid()))
    try:
        with open(tmp, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
        _fsync_directory(path.parent)  # the rename itself survives a power cut too
    except OSError as error:
        if error.errno is None:
            raise
        # The temporary file is this function's business: an error names the path saved to (errno's subclass:
        # PermissionError, ...). A failed write or fsync names no file at all.
        raise OSError(error.errno, error.strerror, str(path)) from error
    finally:
        if tmp.exists():
            tmp.unlink()


def _check_replaceable(path: pathlib.Path) -> None:
    """An ``OSError`` naming ``path`` where something other than a writable regular file is there."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISREG(mode):
        kind = "a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"
        raise OSError(errno.EEXIST, f"cannot save the model to {path}: it is {kind}, which a save does not replace", str(path))
    if not mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH) or not os.access(path, os.W_OK):  # root may write any
        raise PermissionError(errno.EACCES, f"cannot save the model to {path}: the file is read-only, which a save "
                              "does not replace (make it writable or remove it first)", str(path))


#: The longest file name most file systems take.
_NAME_MAX = 255


def temporary_name(name: str, pid: int) -> str:
    """
    The name of a save's temporary file of the file ``name``: ``.<name>.tmp-<pid>``, or, where that
    would be longer than a file name may be, ``.<SHA-1 of name>.tmp-<pid>``.
    """
    plain = f".{name}.tmp-{pid}"
    if len(plain.encode()) <= _NAME_MAX:
        return plain
    return f".{hashlib.sha1(name.encode()).hexdigest()}.tmp-{pid}"


def remove_stale_temporary_files(path: pathlib.Path) -> list[pathlib.Path]:
    """
    Remove the temporary files of ``path`` (``temporary_name``) whose process is not running: left
    by a save that was killed. Those of running processes (another save of the same path) stay.
    """
    removed = []
    for prefix in (f".{path.name}.tmp", f".{hashlib.sha1(path.name.encode()).hexdigest()}.tmp"):
        for tmp in path.parent.glob(f"{glob.escape(prefix)}-*"):
            pid = tmp.name.rpartition("-")[2]
            if pid.isdigit() and int(pid) != os.getpid() and not _is_running(int(pid)):
                try:
                    tmp.unlink()
                    removed.append(tmp)
                except FileNotFoundError:  # removed meanwhile by another save of the same path
                    pass
    return removed


def _is_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):  # another user's process, or a platform without signal 0: keep its file
        return True
    return True


def read_model_file(path: str | pathlib.Path | io.BufferedIOBase) -> bytes:
    """The bytes of a model file (``.zip`` added where the path has none and only that exists)."""
    if isinstance(path, (io.BufferedIOBase, io.RawIOBase)) or hasattr(path, "read"):
        return path.read()  # type: ignore[union-attr]
    path = pathlib.Path(path)
    if not path.exists() and path.suffix != ".zip" and path.with_suffix(path.suffix + ".zip").exists():
        path = path.with_suffix(path.suffix + ".zip")
    if not path.exists():
        raise FileNotFoundError(f"no ANQ model at {path}")
    mode = os.stat(path).st_mode
    if not stat.S_ISREG(mode):  # a FIFO would block the read until a writer came, a device never end
        kind = "a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "a device or socket"
        raise ValueError(f"{path} is not an ANQ model file: it is {kind}, not a regular file")
    with contextlib.suppress(OSError):  # a directory this process may not write: the next save's business
        remove_stale_temporary_files(path)
    with open(path, "rb") as file:
        # A zip ends with its directory's end record: without one in the last bytes, the file (e.g. a
        # large sparse one) is refused before it is read whole.
        size = file.seek(0, os.SEEK_END)
        file.seek(max(0, size - _END_RECORD_SEARCH))
        if b"PK\x05\x06" not in file.read():
            raise ValueError(f"{path} is not an ANQ model file: not a readable zip archive {_DAMAGED}")
        file.seek(0)
        return file.read()


#: How far from the end of a zip its end record can begin: 22 bytes and a comment of up to 65,535.
_END_RECORD_SEARCH = 22 + 65_535


def read_anq_members(raw: bytes, path: Any) -> tuple[bytes, dict[str, Any]]:
    """
    ANQ's members of a model file (the memory's bytes, ANQ's state), once the whole file is known to
    load: a zip whose every member is there once, passes its CRC-32 and inflates to no more than it
    may; this format's version and an RNG state that fits; the memory matching its SHA-256; SB3's
    ``data`` JSON and its ``.pth`` members torch files that load with ``weights_only``. Any failure
    is one ``ValueError`` naming the file and the member. These checks catch accidents, not
    tampering (docs/file-format.md): a model file must come from a trusted source.
    """
    if not _ends_with_its_directory(raw):
        raise ValueError(f"{path} is not an ANQ model file: not a readable zip archive {_DAMAGED}")
    try:
        archive = zipfile.ZipFile(io.BytesIO(raw))
    except Exception:  # zipfile raises several types on a damaged directory; any of them means the same
        raise ValueError(f"{path} is not an ANQ model file: not a readable zip archive {_DAMAGED}") from None
    with archive:
        infos = archive.infolist()
        try:
            _refuse_repeated_names(infos)
        except ValueError as error:
            raise ValueError(f"{path} is corrupted: {error} {_DAMAGED}") from None
        missing = sorted(set(REQUIRED_MEMBERS) - {info.filename for info in infos})
        if missing:
            raise ValueError(
                f"{path} is not an ANQ model file: it lacks {missing} (a model of another algorithm, one saved "
                "by something other than ANQ.save, or a damaged file). Load it with the class that saved it."
            )
        members = {info.filename: _read_member(archive, info, path) for info in infos}
    state = _parse_member(path, STATE_MEMBER, members[STATE_MEMBER], _check_state)
    memory_bytes = members[MEMORY_MEMBER]
    checksum = _parse_member(path, CHECKSUM_MEMBER, members[CHECKSUM_MEMBER], lambda text: text.strip())
    if hashlib.sha256(memory_bytes).hexdigest() != checksum:
        raise ValueError(f"{path} is corrupted: its member {MEMORY_MEMBER} does not match its SHA-256 checksum "
                         f"({CHECKSUM_MEMBER}) {_DAMAGED}")
    policy_sha256 = state.get("policy_sha256")
    if policy_sha256 is not None and hashlib.sha256(members[POLICY_MEMBER]).hexdigest() != policy_sha256:
        raise ValueError(f"{path} does not fit together: its member {POLICY_MEMBER!r} is not the Sim-Encoder its memory "
                         f"was saved with (its SHA-256 is not the one {STATE_MEMBER} records): another model's weights? "
                         "The memory's embeddings and index come from the saved Sim-Encoder: use the file as ANQ.save wrote it.")
    _parse_member(path, "data", members["data"], _check_data)
    for name in members:
        if name.endswith(".pth"):
            _check_torch_member(path, name, members[name])
    return memory_bytes, state


def _refuse_repeated_names(infos: list[zipfile.ZipInfo]) -> None:
    names = [info.filename for info in infos]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"its member {repeated[0]!r} appears {names.count(repeated[0])} times")


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, path: Any) -> bytes:
    """
    The member's bytes, checked against its CRC-32. A stored member (all of ANQ.save's) holds what it
    declares, so its size is bounded by the file's; a compressed one (a re-zipped or crafted file) is
    refused before it is inflated if it declares more than ``SB3_MEMBER_MAX_BYTES``, and zipfile
    inflates none past its declared size.
    """
    where = f"{path} is corrupted: its member {info.filename!r}"
    if info.compress_type == zipfile.ZIP_STORED and info.file_size != info.compress_size:
        raise ValueError(f"{where} declares {info.file_size:,} bytes but holds {info.compress_size:,} {_DAMAGED}")
    if info.compress_type != zipfile.ZIP_STORED and info.filename == MEMORY_MEMBER:
        raise ValueError(f"{where} is compressed by the zip: ANQ.save stores it as it is (its arrays are deflated) {_DAMAGED}")
    if info.compress_type != zipfile.ZIP_STORED and info.file_size > SB3_MEMBER_MAX_BYTES:
        raise ValueError(f"{where} declares {info.file_size:,} bytes inflated, more than {SB3_MEMBER_MAX_BYTES:,} {_DAMAGED}")
    try:
        with archive.open(info) as member:
            data = member.read(info.file_size + 1)
    except Exception as error:  # zlib, zipfile (a bad CRC-32), EOFError on a cut stream: a damaged member
        raise ValueError(f"{where} does not read ({type(error).__name__}: {error or 'cut short'}) {_DAMAGED}") from None
    if len(data) != info.file_size:
        raise ValueError(f"{where} holds {len(data):,} bytes where it declares {info.file_size:,} {_DAMAGED}")
    return data


class FormatVersionError(ValueError):
    """A whole file of another format version."""


def _parse_member(path: Any, name: str, data: bytes, parse: Callable[[str], Any]) -> Any:
    """``parse`` of the member's UTF-8 text; any failure a ``ValueError`` naming the file and the member."""
    try:
        return parse(data.decode("utf-8"))
    except FormatVersionError as error:
        raise ValueError(f"{path}: {error}") from None
    except Exception as error:  # unicode, json, a value of the wrong type: a damaged member
        raise ValueError(f"{path} is corrupted: its member {name!r} does not parse ({type(error).__name__}: {error}) {_DAMAGED}") from None


def _check_state(text: str) -> dict[str, Any]:
    state = json.loads(text)
    if not isinstance(state, dict):
        raise ValueError("not a JSON object")
    version = state.get("format_version")
    if type(version) is not int or version != FILE_FORMAT_VERSION:
        raise FormatVersionError(
            f"it is written in ANQ file format {version!r} ({STATE_MEMBER}); this sb3-anq reads format "
            f"{FILE_FORMAT_VERSION} only. Load it with the sb3-anq version that saved it."
        )
    rng = state.get("action_space_rng")
    if rng is not None:  # it fits a generator of its kind, or the load would fail only after the model is built
        generator = getattr(np.random, rng["bit_generator"]) if rng["bit_generator"] in _BIT_GENERATORS else None
        if generator is None:
            raise ValueError(f"an RNG state of unknown kind {rng['bit_generator']!r}")
        generator().state = rng
    digest = state.get("policy_sha256")  # written since the check of policy.pth; files before it have none
    if digest is not None and not (isinstance(digest, str) and len(digest) == 64):
        raise ValueError(f"its policy_sha256 {digest!r} is not a SHA-256")
    return state


_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")


def _check_data(text: str) -> None:
    data = json.loads(text)
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    missing = [name for name in ("policy_class", "observation_space", "action_space") if name not in data]
    if missing:
        raise ValueError(f"it lacks {missing}")


def _check_torch_member(path: Any, name: str, data: bytes) -> None:
    """
    A ``.pth`` member loads as SB3 will load it (``weights_only``). Torch's own message on a damaged
    one advises loading it without ``weights_only``, which would run whatever it holds: it is not shown.
    """
    try:
        th.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as error:
        raise ValueError(f"{path} is corrupted: its member {name!r} is not a torch file that loads ({type(error).__name__}) "
                         f"{_DAMAGED}") from None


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


# ---------------------------------------------------------------------- RNG states
def rng_state(action_space: spaces.Space) -> dict[str, Any]:
    """
    The action space's RNG state (the uniform random actions), as JSON. ANQ's own generators are
    attributes of the model, saved by SB3 with the rest; numpy's and torch's global states are the
    user's and are neither saved nor restored.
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
      ``EMBEDDING_CHECK_ROWS`` rows, only their CRC-32 (checked when they are computed at load);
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
        # No embedded row (the ring turned over since the last phase, or every row forgotten): nothing
        # for the Sim-Encoder to give again, the empty planes are stored.
        if embed is not None and len(embeddings) and _reproduces(embed, observations[state["has_embedding"]], embeddings):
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


#: The shape of each array of ``encode_memory``: numbers, or names of sizes the arrays define (``_sizes``).
_SHAPES: dict[str, tuple[int | str, ...]] = {
    **{name: () for name in ("format_version", "capacity", "action_dim", "n_envs", "next_key", "next_episode_id",
                             "added_timesteps", "embedding_dim", "embeddings_crc32")},
    "obs_shape": ("obs_dims",), "hnsw": (3,), "env_episode_ids": ("n_envs",), "env_episode_steps": ("n_envs",),
    **{name: ("rows",) for name in (*_ROW_COLUMNS, "keys_steps", "timesteps_steps", "next_observation_derived")},
    **{name: ("index_rows",) for name in ("index_keys_steps", "index_vector_from_row", "index_levels", "index_list_lengths")},
    "index_entry": (2,), "index_build": (2,), "index_neighbor_ids": (4, 1, "ids"), "index_neighbor_kinds": ("kinds",),
    "index_neighbor_ranks": ("ranks",), "sim_states_xor_observation": ("rows", "sims"), "sim_state_observation_column": ("sims",),
    **{f"{name}{part}": (width, columns, rows) for name, columns, rows in (
        ("observations", "obs", "rows"), ("actions", "action_dim", "rows"), ("rewards", 1, "rows"), ("q_values", 1, "rows"),
        ("next_observations", "obs", "unlinked"), ("embeddings", "embedding_dim", "embedded"),
        ("index_vectors", "embedding_dim", "unindexed")) for part, width in (("_high_bytes", 1), (_STORED_SUFFIX, 3))},
}
_BOOLEAN = ("terminated", "truncated", "has_embedding", "next_observation_derived", "index_vector_from_row")


def check_arrays(arrays: dict[str, np.ndarray]) -> None:
    """
    That ``encode_memory``'s arrays fit together, before they are decoded: each of its kind (byte
    planes bytes, flags booleans, the rest integers) and shape (``_SHAPES``: the rows of every column
    alike, the planes as wide as the observation, action and embedding). A ``ValueError`` names the
    first that does not. Values are not checked beyond that: a file edited with care loads.
    """
    for name, array in arrays.items():
        if name not in _SHAPES:
            raise ValueError(f"it holds an array {name!r} that file format {FILE_FORMAT_VERSION} does not have")
        kind = "b" if name in _BOOLEAN else "u" if name.endswith(("_bytes", "neighbor_kinds", "neighbor_ids")) else "iu"
        if array.dtype.kind not in kind or (kind == "u" and array.dtype != np.uint8):
            raise ValueError(f"its array {name} is of type {array.dtype}")
    sizes: dict[str, int] = {}
    for name in ("action_dim", "n_envs", "embedding_dim"):
        if name in arrays and arrays[name].shape == ():
            sizes[name] = int(arrays[name])
    if "obs_shape" in arrays and arrays["obs_shape"].ndim == 1:
        sizes["obs"] = int(np.prod(arrays["obs_shape"], dtype=np.int64))
    for name, size, flags in (("unlinked", "rows", "next_observation_derived"), ("embedded", "rows", "has_embedding"),
                              ("unindexed", "index_rows", "index_vector_from_row")):
        if flags in arrays and arrays[flags].ndim == 1:
            selected = int(arrays[flags].sum())
            sizes[name] = len(arrays[flags]) - selected if name != "embedded" else selected
    for name, array in arrays.items():
        wanted = _SHAPES[name]
        bound = tuple(sizes.setdefault(d, array.shape[i]) if isinstance(d, str) and i < array.ndim else d
                      for i, d in enumerate(wanted))
        if array.shape != bound:
            raise ValueError(f"its array {name} has shape {array.shape}, where the others make it {bound}")
    if "rows" in sizes and "capacity" in arrays and sizes["rows"] > int(arrays["capacity"]):
        raise ValueError(f"it holds {sizes['rows']} rows, more than its capacity {int(arrays['capacity'])}")


def decode_memory(arrays: dict[str, np.ndarray], embed: Embed | None = None) -> tuple[dict[str, np.ndarray], HNSWIndex | None]:
    """The memory's ``state_dict`` and its index again, from ``encode_memory``'s arrays (``check_arrays``)."""
    check_arrays(arrays)
    check_hnsw_settings(*(int(x) for x in arrays["hnsw"]))  # before any of them reaches FAISS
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
    check_saved_keys(state, state["keys"])  # the index's vectors are looked up by key
    index = _decode_index(arrays, state) if "index_neighbor_kinds" in arrays else None
    if digest is not None and digest.result() != int(arrays["embeddings_crc32"]):
        warnings.warn(
            "the embeddings the Sim-Encoder computes here differ from those saved, in some bits (float "
            "rounding of another CPU, thread count or torch version): the memory holds those computed "
            "here, so the policy may differ from the saved one in rare choices, and resumed training is "
            "not bit-exact. The rest of the memory is as saved. To move a model between devices exactly, "
            "save it with ANQ.save(path, store_embeddings=True).",
            stacklevel=5,  # past memory_from_bytes, load_memory and ANQ.load: the user's call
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
    rows = np.searchsorted(state["keys"], index_keys[from_row])
    if len(rows) and (rows.max() >= len(state["keys"]) or (state["keys"][rows] != index_keys[from_row]).any()):
        raise ValueError("saved memory is inconsistent: an index vector is left to a row it does not hold")
    vectors[from_row] = state["embeddings"][rows]
    if not np.isfinite(vectors).all():
        bad = np.flatnonzero(~np.isfinite(vectors).all(axis=1))
        raise ValueError(f"saved memory is inconsistent: its index vectors of key(s) {index_keys[bad[:5]].tolist()} are NaN or infinite")
    offsets = np.concatenate([[0], np.cumsum(arrays["index_list_lengths"], dtype=np.int64)]).astype(np.uint64)
    graph = {"levels": np.asarray(arrays["index_levels"], dtype=np.int32), "offsets": offsets,
             "entry": arrays["index_entry"], "build": arrays["index_build"]}
    if int(graph["build"][0]) != int(arrays["hnsw"][0]):
        raise ValueError(f"its graph was built with M={int(graph['build'][0])}, the memory's hnsw_m is {int(arrays['hnsw'][0])}")
    check_graph(graph, len(vectors))  # the lists' lengths before they are decoded: FAISS trusts them all
    streams = {name: arrays[f"index_neighbor_{name}"] for name in ("kinds", "ids", "ranks")}
    graph["neighbors"] = _decode_neighbors(streams, offsets)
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


#: ``ast.parse`` (numpy's .npy header parsing) is not thread-safe in CPython 3.11 ("AST constructor
#: recursion depth mismatch"): the memory's arrays are decoded beside the graph's thread.
_NPY_HEADER_LOCK = threading.Lock()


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
    (a check of float rounding: the SHA-256 of the whole memory is the check against damage), 8x faster
    than a SHA-256 over 128 MB."""
    return zlib.crc32(np.ascontiguousarray(array).data)

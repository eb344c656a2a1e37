"""ANQ's model file: SB3's zip plus the memory, its checksum and ANQ's state, written atomically.

The file is SB3's save file (``data``, ``policy.pth``, ...) with three more members:

- ``anq_memory.npz``: the memory's ``state_dict`` (rows, q values, what the embeddings and the HNSW
  index are derived from at load), its integer and boolean arrays deflated;
- ``anq_memory.sha256``: its SHA-256, checked at load;
- ``anq_state.json``: the file format version and the action space's RNG state.

(Not ``*.pth``: SB3 reads those as torch state dicts.)
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pathlib
import struct
import zipfile
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_anq.common.memory import KeyValueMemory

MEMORY_MEMBER = "anq_memory.npz"
CHECKSUM_MEMBER = "anq_memory.sha256"
STATE_MEMBER = "anq_state.json"
#: 2: the memory stores each value once (``KeyValueMemory.state_dict``), partly deflated. 1 (sb3-anq 0.1, 0.2):
#: every column, the embeddings and the serialised index, uncompressed. Both load.
FILE_FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
#: zlib level of the memory's deflated arrays: their size is about the same at any level, 1 is the fastest.
COMPRESS_LEVEL = 1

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
    """The memory's state dict as an ``.npz`` file image (empty for no memory)."""
    if memory is None:
        return b""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as npz:
        for name, array in memory.state_dict(embed).items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
            # Float columns deflate by about 5%: stored as they are. The others (keys, steps, flags, the
            # XORed simulator states) deflate to a fraction.
            compress = zipfile.ZIP_STORED if array.dtype.kind == "f" else zipfile.ZIP_DEFLATED
            npz.writestr(f"{name}.npy", member.getvalue(), compress_type=compress, compresslevel=COMPRESS_LEVEL)
    return buffer.getvalue()


def memory_from_bytes(memory: KeyValueMemory, data: bytes, embed: Embed | None = None) -> None:
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        memory.load_state_dict({name: npz[name] for name in npz.files}, embed)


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

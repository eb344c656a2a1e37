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

import contextlib
import errno
import glob
import hashlib
import io
import json
import os
import pathlib
import stat
import struct
import zipfile
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_anq.memory import KeyValueMemory
from sb3_anq.memory.codec import Embed
from sb3_anq.memory.npz import memory_from_bytes, memory_to_bytes, refuse_repeated_names

MEMORY_MEMBER = "anq_memory.npz"
POLICY_MEMBER = "policy.pth"
CHECKSUM_MEMBER = "anq_memory.sha256"
STATE_MEMBER = "anq_state.json"
#: The one format this version writes and reads (docs/file-format.md).
FILE_FORMAT_VERSION = 2
#: The most a member of SB3's that the zip compressed may inflate to (ANQ.save and SB3 store every
#: member as it is, so only a re-zipped or crafted file has one): far above any Sim-Encoder's weights.
SB3_MEMBER_MAX_BYTES = 256 * 2**20
#: The members a model file cannot do without.
REQUIRED_MEMBERS = ("data", "policy.pth", "policy.optimizer.pth", MEMORY_MEMBER, CHECKSUM_MEMBER, STATE_MEMBER)

_DAMAGED = "(truncated or corrupted?); it cannot be loaded: use an earlier copy of the model."


def load_memory(memory: KeyValueMemory, data: bytes, embed: Embed | None, path: Any) -> None:
    """``memory_from_bytes`` for ``ANQ.load``: a failure is a ``ValueError`` naming the file and the member."""
    try:
        memory_from_bytes(memory, data, embed)
    except ValueError as error:
        raise ValueError(f"cannot load {path}: its memory ({MEMORY_MEMBER}) is damaged or does not fit this model: {error}") from None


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
            refuse_repeated_names(infos)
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

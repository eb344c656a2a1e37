"""Files that cannot be loaded, made at test time in a temporary folder: a corpus of damaged and
crafted model files (truncations, flipped bytes, members and the memory's arrays rewritten with valid
checksums, removed, repeated, size bombs, files of other kinds), each refused with one ``ValueError``
naming the file (and the member at fault) or, where the damage carries nothing, loaded whole; a
deflate bomb refused with little memory; saving into a full disk; temporary files of killed saves.
"""

import hashlib
import io
import json
import os
import struct
import subprocess
import sys
import warnings
import zipfile
import zlib

import numpy as np
import pytest
import torch as th
from conftest import assert_same_model
from stable_baselines3 import SAC, TD3

import sb3_anq.common.save_util as save_util
from sb3_anq import ANQ
from sb3_anq.common.save_util import CHECKSUM_MEMBER, MEMORY_MEMBER, STATE_MEMBER

#: What torch says of a file it refuses with ``weights_only``: advice a user must not follow.
TORCH_ADVICE = "weights_only"


# ---------------------------------------------------------------------------------------- making files
def members_of(raw):
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        return [(info.filename, archive.read(info)) for info in archive.infolist()]


def zip_of(members, compress=()):
    """A zip of ``(name, bytes)`` members (CRCs computed), those named in ``compress`` deflated."""
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Duplicate name": wanted here
        with zipfile.ZipFile(buffer, "w") as archive:
            for name, data in members:
                archive.writestr(name, data, zipfile.ZIP_DEFLATED if name in compress else zipfile.ZIP_STORED)
    return buffer.getvalue()


def with_memory(members, arrays):
    """``members`` with the memory's zip made of ``arrays`` (``(name, bytes)``), its SHA-256 recomputed."""
    memory = zip_of(arrays)
    replaced = {MEMORY_MEMBER: memory, CHECKSUM_MEMBER: hashlib.sha256(memory).hexdigest().encode()}
    return [(name, replaced.get(name, data)) for name, data in members]


def declaring(raw, member, size):
    """``raw`` with ``member``'s uncompressed size set to ``size`` in its local header and the directory."""
    out = bytearray(raw)
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        info = archive.getinfo(member)
        struct.pack_into("<I", out, info.header_offset + 22, size)
        end = raw.rfind(b"PK\x05\x06")
        position = struct.unpack("<I", raw[end + 16 : end + 20])[0]
        while raw[position : position + 4] == b"PK\x01\x02":
            name_length, extra, comment = struct.unpack("<HHH", raw[position + 28 : position + 34])
            if raw[position + 46 : position + 46 + name_length].decode() == member:
                struct.pack_into("<I", out, position + 24, size)
            position += 46 + name_length + extra + comment
    return bytes(out)


def npy(array):
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.asanyarray(array), allow_pickle=False)
    return buffer.getvalue()


def deflate_bomb(header_shape, inflated_bytes, dtype="|u1"):
    """
    A zlib stream of an ``.npy`` header declaring ``header_shape`` followed by ``inflated_bytes`` zeros,
    made in a second without deflating them: a block of 16 MiB of zeros after a full flush deflates to
    the same bytes each time, and the Adler-32 of zeros is arithmetic.
    """
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": dtype, "fortran_order": False, "shape": header_shape})
    header = header.getvalue()
    chunk = 16 * 2**20
    deflate = zlib.compressobj(1)
    first = deflate.compress(header) + deflate.compress(bytes(chunk)) + deflate.flush(zlib.Z_FULL_FLUSH)
    block = deflate.compress(bytes(chunk)) + deflate.flush(zlib.Z_FULL_FLUSH)
    n_blocks = inflated_bytes // chunk
    adler = zlib.adler32(header)
    a, b = adler & 0xFFFF, adler >> 16
    b = (b + a * n_blocks * chunk) % 65521  # each zero adds a to b and nothing to a
    return first + block * (n_blocks - 1) + b"\x03\x00" + struct.pack(">I", (b << 16) | a)


def corpus(raw, tmp_path):
    """``[(label, path, member at fault or None)]``: every way of a file not to load made here."""
    members = members_of(raw)
    names = [name for name, _ in members]
    memory_arrays = members_of(dict(members)[MEMORY_MEMBER])
    rng = np.random.default_rng(0)
    cases = []

    def add(label, data, member=None):
        path = tmp_path / f"{len(cases):03d}-{label}.zip"
        path.write_bytes(data)
        cases.append((label, path, member))

    add("empty", b"")
    add("text", b"not a model\n" * 100)
    add("random", rng.bytes(30_000))
    for fraction in (0.001, 0.05, 0.3, 0.5, 0.7, 0.95, 0.999):
        add(f"cut-{fraction}", raw[: int(len(raw) * fraction)])
    add("cut-one-byte", raw[:-1])
    add("one-byte-more", raw + b"\0")
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        middles = {info.filename: info.header_offset + 30 + len(info.filename) + info.compress_size // 2
                   for info in archive.infolist()}
    for name, position in middles.items():
        add(f"flipped-middle-{name}", flip(raw, position), name)
    for position in rng.integers(0, len(raw), 30):
        add(f"flipped-{position}", flip(raw, int(position)))
    for name, data in members:
        others = [(n, d) for n, d in members if n != name]
        add(f"without-{name}", zip_of(others), name)
        add(f"twice-{name}", zip_of([*members, (name, data)]), name)
        add(f"garbage-{name}", zip_of([(n, rng.bytes(len(d)) if n == name else d) for n, d in members]), name)
        add(f"empty-{name}", zip_of([(n, b"" if n == name else d) for n, d in members]), name)
        add(f"half-{name}", zip_of([(n, d[: len(d) // 2] if n == name else d) for n, d in members]), name)
        add(f"json-list-{name}", zip_of([(n, b"[1, 2]" if n == name else d) for n, d in members]), name)
        add(f"declares-4GB-{name}", declaring(raw, name, 0xF0000000), name)
        add(f"declares-less-{name}", declaring(raw, name, max(len(data) // 2, 1)), name)
        bomb = zip_of(members, compress=(name,))
        add(f"deflated-declares-4GB-{name}", declaring(bomb, name, 0xF0000000), name)
    add("zip-in-policy", zip_of([(n, zip_of([("x", b"y")]) if n == "policy.pth" else d) for n, d in members]), "policy.pth")
    th_garbage = io.BytesIO()
    th.save({"not": "weights", "x": th.zeros(3)}, th_garbage)
    add("torch-other-weights", zip_of([(n, th_garbage.getvalue() if n == "policy.pth" else d) for n, d in members]))
    state = json.loads(dict(members)[STATE_MEMBER])
    for label, value in (("1", 1), ("3", 3), ("str", "2"), ("float", 2.0), ("none", None), ("true", True)):
        add(f"format-{label}", zip_of([(n, json.dumps({**state, "format_version": value}).encode() if n == STATE_MEMBER else d)
                                       for n, d in members]), STATE_MEMBER)
    for label, rng_value in (("list", [1]), ("unknown", {"bit_generator": "Nope"}), ("bad", {"bit_generator": "PCG64", "state": 1})):
        add(f"rng-{label}", zip_of([(n, json.dumps({**state, "action_space_rng": rng_value}).encode() if n == STATE_MEMBER else d)
                                    for n, d in members]), STATE_MEMBER)
    add("data-no-spaces", zip_of([(n, b'{"gamma": 0.9}' if n == "data" else d) for n, d in members]), "data")
    # the memory's arrays, each rewritten with the memory's SHA-256 recomputed
    for index, (name, data) in enumerate(memory_arrays):
        def variant(label, new):
            arrays = [(n, new if n == name else d) for n, d in memory_arrays]
            add(f"array-{label}-{name}", zip_of(with_memory(members, arrays)), MEMORY_MEMBER)

        image = zlib.decompress(data) if name.endswith(".zlib") else data
        array = np.lib.format.read_array(io.BytesIO(image))
        # each array with a shape the others do not give it, and one more damage in turn (a load builds the model: slow)
        others = [("garbage", rng.bytes(max(len(data), 8))), ("empty", b""), ("cut", data[: len(data) // 2]),
                  ("dtype", array.astype(np.complex64).ravel()), ("large", np.arange(5000, dtype=np.int64)),
                  ("trailing", data + b"xyz" if name.endswith(".zlib") else npy(np.zeros((2, 2))))]
        if array.ndim:  # a 0-d array's value edited is an edit, not damage the file can show
            others.append(("scalar", np.array(7, array.dtype)))
        for label, other in [("shape", np.zeros((3, 5), array.dtype)), others[index % len(others)]]:
            if isinstance(other, np.ndarray):
                other = zlib.compress(npy(other)) if name.endswith(".zlib") else npy(other)
            variant(label, other)
    add("array-removed", zip_of(with_memory(members, memory_arrays[1:])), MEMORY_MEMBER)
    add("array-unknown", zip_of(with_memory(members, [*memory_arrays, ("other.npy", npy(np.zeros(3)))])), MEMORY_MEMBER)
    add("array-twice", zip_of(with_memory(members, [*memory_arrays, memory_arrays[3]])), MEMORY_MEMBER)
    not_zip = b"PK not a zip"
    add("memory-not-a-zip", zip_of([(n, not_zip if n == MEMORY_MEMBER else hashlib.sha256(not_zip).hexdigest().encode()
                                     if n == CHECKSUM_MEMBER else d) for n, d in members]), MEMORY_MEMBER)
    small_bomb = deflate_bomb((1, 3, 4), 64 * 2**20)  # declares 12 bytes, inflates to 64 MiB
    huge_header = deflate_bomb((1, 3, 2**24), 64 * 2**20)
    for label, stream in (("bomb-small-header", small_bomb), ("bomb-huge-header", huge_header)):
        arrays = [(n, stream if n == "observations_high_bytes.npy.zlib" else d) for n, d in memory_arrays]
        add(label, zip_of(with_memory(members, arrays)), MEMORY_MEMBER)
    for other in (SAC, TD3):
        buffer = io.BytesIO()
        other("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8])).save(buffer)
        add(f"other-algorithm-{other.__name__}", buffer.getvalue())
    assert len(names) == 9
    return cases


def flip(raw, position):
    damaged = bytearray(raw)
    damaged[position] ^= 0x5A
    return bytes(damaged)


# ---------------------------------------------------------------------------------------- the corpus
def test_every_crafted_or_damaged_file_gets_one_clear_value_error(saved, tmp_path):
    model, path = saved
    cases = corpus(path.read_bytes(), tmp_path)
    unclear, changed, loaded = [], [], []
    for label, case, member in cases:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # a refusal is one error, not a warning beside it
                warnings.filterwarnings("ignore", message=".*(precision lowered|Box bound precision)")
                result = ANQ.load(case)
        except ValueError as error:
            message = str(error)
            if str(case) not in message or (member and member not in message) or TORCH_ADVICE in message:
                unclear.append((label, type(error).__name__, message))
        except Exception as error:  # noqa: BLE001 (the corpus counts what is not a ValueError)
            unclear.append((label, type(error).__name__, str(error)))
        else:
            # only damage that carries nothing loads (a CRC field, a byte of SB3's version text): the same model
            try:
                assert_same_model(model, result)
            except AssertionError as error:
                changed.append((label, str(error).splitlines()[0]))
            loaded.append(label)
    assert not unclear, "\n".join(map(str, unclear))
    assert not changed, "\n".join(map(str, changed))
    assert len(cases) >= 200 and len(loaded) <= 15, (len(cases), loaded)


def test_a_gib_deflate_bomb_is_refused_before_it_is_inflated(saved, tmp_path):
    """1 GiB of zeros behind an array header that declares 12 bytes, and behind one that declares 1 GiB:
    both refused, the process's peak resident memory grows by less than 64 MiB."""
    _, path = saved
    members = members_of(path.read_bytes())
    memory_arrays = members_of(dict(members)[MEMORY_MEMBER])
    files = []
    for label, shape in (("small", (1, 3, 4)), ("huge", (1, 3, 2**30 // 3))):
        arrays = [(n, deflate_bomb(shape, 2**30) if n == "observations_high_bytes.npy.zlib" else d) for n, d in memory_arrays]
        files.append(tmp_path / f"bomb-{label}.zip")
        files[-1].write_bytes(zip_of(with_memory(members, arrays)))
        assert files[-1].stat().st_size < 10 * 2**20
    outer = tmp_path / "bomb-outer.zip"  # the zip's own member, deflated, declaring 1 GiB
    outer.write_bytes(zip_of([(n, bytes(2**20) if n == "policy.pth" else d) for n, d in members], compress=("policy.pth",)))
    outer.write_bytes(declaring(outer.read_bytes(), "policy.pth", 2**30))
    files.append(outer)
    peak = peak_rss_growth_mib(path, [f"""
try:
    ANQ.load({str(file)!r})
except ValueError as error:
    print("REFUSED", error)
""" for file in files])
    assert peak["refused"] == len(files), peak
    assert peak["growth_mib"] < 64, peak


def peak_rss_growth_mib(model_path, snippets):
    """
    Run ``snippets`` in a fresh process once it has loaded the model at ``model_path`` (the imports, the
    first model built); its peak RSS growth over that (``VmHWM``, reset first).
    """
    script = (
        "import re\nfrom sb3_anq import ANQ\n"
        "def hwm():\n    return int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1))\n"
        f"ANQ.load({str(model_path)!r})\n"
        "open('/proc/self/clear_refs', 'w').write('5')\nbefore = hwm()\nprint('BEFORE_KIB', before)\n"
        + "".join(snippets)
        + "print('GROWTH_KIB', hwm() - before)\n"
    )
    if not os.path.exists("/proc/self/clear_refs"):
        pytest.skip("peak RSS is measured through /proc (Linux)")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                         cwd=os.path.dirname(os.path.dirname(__file__)))
    assert out.returncode == 0, out.stderr
    growth = int(out.stdout.split("GROWTH_KIB")[1])
    return {"refused": out.stdout.count("REFUSED"), "growth_mib": growth / 1024, "stdout": out.stdout[-2000:]}


# ---------------------------------------------------------------------------------------- saving
def test_save_into_a_full_disk_names_the_path_and_leaves_the_previous_file(saved, tmp_path, monkeypatch):
    model, original = saved
    path = tmp_path / "anq.zip"
    path.write_bytes(original.read_bytes())
    real_open = open

    class FullDisk:
        def __init__(self, file):
            self.file = file

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return self.file.__exit__(*exc)

        def write(self, data):
            self.file.write(data[:1000])
            raise OSError(28, "No space left on device")

        def __getattr__(self, name):
            return getattr(self.file, name)

    monkeypatch.setattr(save_util, "open", lambda *args, **kwargs: FullDisk(real_open(*args, **kwargs)), raising=False)
    with pytest.raises(OSError, match=r"\[Errno 28\] No space left on device: '.*anq.zip'") as error:
        model.save(path)
    assert error.value.errno == 28 and error.value.filename == str(path)
    assert path.read_bytes() == original.read_bytes()
    assert [p.name for p in tmp_path.iterdir()] == ["anq.zip"]


def test_the_next_save_removes_temporary_files_of_killed_saves(saved, tmp_path):
    """A kill during save leaves ``.NAME.tmp-PID``: the next save of the same path removes those whose
    process is gone, and keeps those of a running process (a save in progress) and of other paths."""
    model, original = saved
    path = tmp_path / "anq.zip"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = tmp_path / f".anq.zip.tmp-{dead.pid}"
        running = tmp_path / f".anq.zip.tmp-{alive.pid}"
        other_path = tmp_path / f".other.zip.tmp-{dead.pid}"
        for file in (stale, running, other_path):
            file.write_bytes(b"half a model")
        model.save(path)
        assert not stale.exists() and running.exists() and other_path.exists()
        assert_same_model(model, ANQ.load(path))
    finally:
        alive.kill()
        alive.wait()


def test_the_checksums_catch_accidents_not_edits(saved, tmp_path):
    """A reward's sign edited in the memory, its SHA-256 recomputed: the file loads with the edit. The
    checks are against damage; a model file must come from a trusted source (docs/file-format.md)."""
    model, path = saved
    members = members_of(path.read_bytes())
    arrays = members_of(dict(members)[MEMORY_MEMBER])
    name = "rewards_high_bytes.npy.zlib"
    planes = np.lib.format.read_array(io.BytesIO(zlib.decompress(dict(arrays)[name])))
    planes[0, 0, 0] ^= 0x80  # the sign bit of the oldest row's reward
    edited = tmp_path / "edited.zip"
    edited.write_bytes(zip_of(with_memory(members, [(n, zlib.compress(npy(planes)) if n == name else d) for n, d in arrays])))
    loaded = ANQ.load(edited)
    oldest = model.memory.live_keys()[:1]
    assert loaded.memory.get(oldest)["reward"] == -model.memory.get(oldest)["reward"]

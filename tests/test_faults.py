"""
Faults injected into training, saving, loading and acting (issue 43): states that are legal but
rare (no embedded row, a phase interrupted by Ctrl-C, every neighbour found overwritten), model
files whose values were edited with their checksums recomputed (a graph FAISS would crash on, values
that do not fit together) and odd paths to save to or load from. Each is refused with a clear error
naming the problem, or handled with no data lost; none takes the process down.
"""

from __future__ import annotations

import sys
import warnings
import zlib

import numpy as np
import pytest
from conftest import TINY, assert_same_model
from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ


def tiny(**kwargs) -> ANQ:
    return ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **{**TINY, **kwargs})


def round_trip(model: ANQ, path) -> ANQ:
    model.save(path)
    loaded = ANQ.load(path, env=model.env)
    assert_same_model(model, loaded)
    return loaded


# ---------------------------------------------------------------------------------------- 1. no embedded row
def test_save_with_no_embedded_row_after_the_ring_turned_over(tmp_path):
    # buffer_size < train_freq: 200 steps after the first phase every row it embedded is overwritten.
    model = tiny(buffer_size=150, train_freq=200)
    model.learn(350)
    assert model._n_learning_phases == 1 and not model.memory.has_embedding.any()
    loaded = round_trip(model, tmp_path / "wrapped.zip")
    loaded.learn(200, reset_num_timesteps=False)  # and it trains on
    assert loaded._n_learning_phases == 2


def test_save_after_every_row_is_forgotten(tmp_path):
    model = tiny()
    model.learn(250)
    model.forget(model.memory.live_keys())
    loaded = round_trip(model, tmp_path / "forgotten.zip")
    assert len(loaded.memory) == 0 and loaded.memory.next_key == 250


# ---------------------------------------------------------------------------------------- 2. Ctrl-C in INDEX
def test_ctrl_c_during_the_index_build_keeps_the_last_complete_index(tmp_path, monkeypatch):
    from sb3_anq.memory.index import HNSWIndex

    model = tiny()
    model.learn(400)  # two phases
    memory = model.memory
    index, index_keys, q = memory.hnsw_index, memory.index_keys.copy(), memory.q_values.copy()
    vectors = index.vectors()

    def interrupted(self, vectors):
        raise KeyboardInterrupt

    monkeypatch.setattr(HNSWIndex, "add", interrupted)
    with pytest.raises(KeyboardInterrupt):
        model.learn(200, reset_num_timesteps=False)
    monkeypatch.undo()
    assert memory.hnsw_index is index and np.array_equal(memory.index_keys, index_keys)
    assert np.array_equal(memory.hnsw_index.vectors(), vectors)
    indexed = index_keys[memory.contains(index_keys)]
    assert len(indexed) and np.array_equal(memory.q_of(indexed), q[indexed % memory.capacity])  # UPDATE comes after
    observations = memory.get(memory.live_keys()[:64])["observation"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        decision = model.policy.choose(observations)
        actions = model.predict(observations, deterministic=True)[0]
    assert (decision.chosen >= 0).all() and not [w for w in caught if "uniformly at random" in str(w.message)]
    assert np.array_equal(model.predict(observations, deterministic=True)[0], actions)
    loaded = round_trip(model, tmp_path / "interrupted.zip")
    assert np.array_equal(loaded.predict(observations, deterministic=True)[0], actions)


def test_the_random_action_warning_says_why():
    model = tiny()
    with pytest.warns(UserWarning, match="no learning phase has completed yet"):
        model.predict(np.zeros((1, 3), np.float32), deterministic=True)
    model.learn(200)
    model.forget(model.memory.live_keys())
    with pytest.warns(UserWarning, match="every row of the memory's index was overwritten or forgotten"):
        model.predict(np.zeros((1, 3), np.float32), deterministic=True)


# ---------------------------------------------------------------------------------------- 3. overwritten neighbours
def test_the_deterministic_policy_is_a_function_of_the_observation_when_its_neighbours_were_overwritten():
    # The case: the ring turns over between phases, and for some states every neighbour found
    # was overwritten; they are searched again among the live rows instead of acting at random.
    model = tiny(buffer_size=600, train_freq=200, n_neighbors=5)
    model.learn(1100)
    memory = model.memory
    assert memory.oldest_slot_key > memory.index_keys[0]  # rows indexed at the last phase were overwritten
    observations = memory.get(memory.live_keys())["observation"]
    index = memory._index
    plain = index._live_results(*index.hnsw.search(np.ascontiguousarray(model.policy.embed(observations)), 5),
                                memory.oldest_slot_key)[0]
    assert ((plain < 0).all(axis=1)).any(), "no state has all its neighbours overwritten: the test tests nothing"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no random action, so no warning
        first = model.predict(observations, deterministic=True)[0]
        decision = model.policy.choose(observations)
        second = model.predict(observations, deterministic=True)[0]
    assert np.array_equal(first, second)
    assert (decision.chosen >= 0).all() and memory.contains(decision.chosen).all()
    assert memory.contains(decision.keys[decision.keys >= 0]).all()


# ---------------------------------------------------------------------------------------- edited files
def edited(path, tmp_path, label: str, **arrays: np.ndarray):
    """A copy of the model file at ``path`` with the memory's ``arrays`` replaced, its SHA-256 recomputed."""
    from test_bad_files import members_of, npy, with_memory, zip_of

    members = members_of(path.read_bytes())
    memory = members_of(dict(members)["anq_memory.npz"])
    replaced = []
    for name, data in memory:
        array_name = name.removesuffix(".zlib").removesuffix(".npy")
        if array_name in arrays:
            data = npy(np.asarray(arrays.pop(array_name)))
            data = zlib.compress(data) if name.endswith(".zlib") else data
        replaced.append((name, data))
    assert not arrays, f"no such arrays: {list(arrays)}"
    out = tmp_path / f"{label}.zip"
    out.write_bytes(zip_of(with_memory(members, replaced)))
    return out


def memory_arrays(path) -> dict[str, np.ndarray]:
    from test_bad_files import members_of

    from sb3_anq.memory.npz import read_memory_arrays

    return read_memory_arrays(dict(members_of(path.read_bytes()))["anq_memory.npz"])


def refused(path, *words: str) -> str:
    """Loading ``path`` raises one ValueError naming the file and ``words``; its message."""
    with pytest.raises(ValueError) as caught:
        ANQ.load(path)
    message = str(caught.value)
    assert str(path) in message and all(word in message for word in words), message
    return message


# ---------------------------------------------------------------------------------------- 4. crafted graphs
def graph_cases(path):
    """``(label, arrays to replace, words the error names)``: graph values FAISS would crash or hang on."""
    from sb3_anq.memory import graph_codec

    arrays = memory_arrays(path)
    n = len(arrays["index_levels"])
    offsets = np.concatenate([[0], np.cumsum(arrays["index_list_lengths"], dtype=np.int64)]).astype(np.uint64)
    streams = {name: arrays[f"index_neighbor_{name}"] for name in ("kinds", "ids", "ranks")}
    neighbors = graph_codec.decode_neighbors(streams, offsets)
    entry, build, hnsw = arrays["index_entry"], arrays["index_build"], arrays["hnsw"]

    def with_neighbor(value):
        changed = neighbors.copy()
        changed[np.flatnonzero(changed >= 0)[7]] = value
        return {f"index_neighbor_{name}": stream for name, stream in graph_codec.encode_neighbors(changed, offsets).items()}

    levels = arrays["index_levels"].copy()
    levels[3] = 40
    lengths = arrays["index_list_lengths"].copy()
    lengths[5] += 4
    return [
        ("neighbor-beyond", with_neighbor(n + 5), (str(n + 5), "neighbour id")),
        ("neighbor-far-beyond", with_neighbor(2**30), (str(2**30), "neighbour id")),
        ("entry-beyond", {"index_entry": np.array([n + 3, entry[1]])}, (str(n + 3), "entry point")),
        ("entry-negative", {"index_entry": np.array([-1, entry[1]])}, ("-1", "entry point")),
        ("max-level-huge", {"index_entry": np.array([entry[0], 10**6])}, ("1000000", "top level")),
        ("node-level-huge", {"index_levels": levels}, ("40 levels",)),
        ("list-longer", {"index_list_lengths": lengths}, ("neighbour lists",)),
        ("build-other-m", {"index_build": np.array([8, build[1]])}, ("M=8", "hnsw_m is 16")),
        ("hnsw-m-0", {"hnsw": np.array([0, hnsw[1], hnsw[2]])}, ("hnsw_m", "got 0")),
        ("hnsw-m-1", {"hnsw": np.array([1, hnsw[1], hnsw[2]])}, ("hnsw_m", "got 1")),
        ("ef-search-0", {"hnsw": np.array([hnsw[0], 0, hnsw[2]])}, ("ef_search", "got 0")),
        ("ef-search-1e9", {"hnsw": np.array([hnsw[0], 10**9, hnsw[2]])}, ("ef_search", "got 1000000000")),
        ("ef-construction-0", {"hnsw": np.array([hnsw[0], hnsw[1], 0])}, ("ef_construction", "got 0")),
    ]


def test_crafted_graph_values_are_refused_before_faiss_sees_them(saved, tmp_path):
    model, path = saved
    for label, arrays, words in graph_cases(path):
        refused(edited(path, tmp_path, label, **arrays), *words)
    # the unedited arrays, written the same way, load: the edits are what is refused
    assert_same_model(model, ANQ.load(edited(path, tmp_path, "unedited", index_entry=memory_arrays(path)["index_entry"])))


def test_memory_settings_faiss_cannot_run_are_refused_at_construction():
    from gymnasium import spaces

    from sb3_anq.memory import ANQMemory

    box = spaces.Box(-1, 1, (3,))
    for kwargs, words in ((dict(hnsw_m=1), "hnsw_m must lie in [2, 1024], got 1"),
                          (dict(ef_search=10**9), "ef_search must lie in [1, 65536], got 1000000000")):
        with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
            ANQMemory(10, box, box, **kwargs)


# ---------------------------------------------------------------------------------------- 5. values that do not fit
def float_planes(name: str, array: np.ndarray) -> dict[str, np.ndarray]:
    from sb3_anq.memory import planes

    return dict(planes.float_planes(name, np.ascontiguousarray(array, dtype=np.float32)))


def value_cases(path):
    """``(label, arrays to replace, words the error names)``: values a trained memory never holds."""
    from sb3_anq.memory import planes

    arrays = memory_arrays(path)
    n = len(arrays["keys_steps"])
    keys = np.cumsum(arrays["keys_steps"])
    cases = []
    for name, shape in (("observations", (3,)), ("actions", (1,)), ("rewards", ()), ("q_values", ())):
        column = planes.float_column(arrays, name, shape).copy()
        for label, value in (("nan", np.nan), ("inf", np.inf), ("-inf", -np.inf)):
            edited_column = column.copy()
            edited_column[4] = value
            cases.append((f"{name}-{label}", float_planes(name, edited_column), (name, str(int(keys[4])), "NaN or infinite")))
    if "next_observations_high_bytes" in arrays and len(arrays["next_observations_high_bytes"][0, 0]):
        column = planes.float_column(arrays, "next_observations", (3,)).copy()
        column[0] = np.nan
        cases.append(("next-observation-nan", float_planes("next_observations", column), ("next_observations", "NaN or infinite")))
    if "index_vectors_high_bytes" in arrays and arrays["index_vectors_high_bytes"].shape[2]:
        column = planes.float_column(arrays, "index_vectors", (arrays["index_vectors_high_bytes"].shape[1],)).copy()
        column[0, 0] = np.inf
        cases.append(("index-vector-inf", float_planes("index_vectors", column), ("index vectors", "NaN or infinite")))
    next_key = int(arrays["next_key"])
    steps = arrays["keys_steps"]
    for label, new_keys, words in (
        ("keys-beyond-next-key", keys + (next_key - keys[-1]), ("keys", str(next_key), "outside")),
        ("keys-negative", keys - keys[0] - 1, ("keys", "-1", "outside")),
        ("keys-repeated", np.concatenate([keys[:1], keys[:-1]]), ("keys", "ascending")),
    ):
        cases.append((label, {"keys_steps": np.diff(new_keys, prepend=0)}, words))
    cases.append(("next-key-small", {"next_key": np.array(int(keys[-1]))}, ("next_key", "outside")))
    envs = arrays["env_indices"].copy()
    envs[2] = 3
    cases.append(("env-index-3", {"env_indices": envs}, ("env_indices", "[3]", "n_envs=1")))
    envs = envs.copy()
    envs[2] = -1
    cases.append(("env-index-negative", {"env_indices": envs}, ("env_indices", "[-1]")))
    index_keys = np.cumsum(arrays["index_keys_steps"])
    cases.append(("index-keys-beyond", {"index_keys_steps": np.diff(index_keys + next_key, prepend=0)}, ("index_keys", "outside")))
    assert len(steps) == n and len(cases) >= 20
    return cases


def test_values_a_trained_memory_never_holds_are_refused_at_load(saved, tmp_path):
    model, path = saved
    for label, arrays, words in value_cases(path):
        refused(edited(path, tmp_path, label, **arrays), *words)


def test_non_finite_stored_embeddings_and_index_vectors_are_refused_at_load(tmp_path):
    from sb3_anq.memory import planes

    model = tiny()
    model.learn(200)
    model.forget(model.memory.live_keys()[:10])  # their index vectors are stored apart
    path = tmp_path / "stored.zip"
    model.save(path, store_embeddings=True)
    arrays = memory_arrays(path)
    for name, words in (("embeddings", ("embeddings", "NaN or infinite")), ("index_vectors", ("index vectors", "NaN or infinite"))):
        column = planes.float_column(arrays, name, (8,)).copy()
        assert len(column), name
        column[1, 3] = np.nan
        refused(edited(path, tmp_path, name, **float_planes(name, column)), *words)


# ---------------------------------------------------------------------------------------- 7. smaller
def test_a_huge_finite_reward_is_named_with_its_step():
    import gymnasium as gym

    class Huge(gym.Wrapper):
        steps = 0

        def step(self, action):
            observation, reward, terminated, truncated, info = self.env.step(action)
            Huge.steps += 1
            return observation, 3e38 if Huge.steps == 150 else reward, terminated, truncated, info

    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0, wrapper_class=Huge), seed=0, **TINY)
    with pytest.raises(ValueError, match=r"largest reward among them is 3e\+38, at env step 150 .*overflow float32"):
        model.learn(200)


def test_saving_through_a_symbolic_link_writes_the_file_it_points_to(saved, tmp_path):
    model, _ = saved
    target = tmp_path / "models" / "anq.zip"
    target.parent.mkdir()
    link = tmp_path / "latest.zip"
    link.symlink_to(target)
    model.save(link)
    assert link.is_symlink() and target.is_file()
    assert_same_model(model, ANQ.load(link))


def test_a_read_only_file_or_a_fifo_at_the_path_is_not_replaced(saved, tmp_path):
    import os

    model, original = saved
    read_only = tmp_path / "kept.zip"
    read_only.write_bytes(b"someone's file")
    read_only.chmod(0o444)
    with pytest.raises(PermissionError, match=f"{read_only}: the file is read-only"):
        model.save(read_only)
    assert read_only.read_bytes() == b"someone's file"
    fifo = tmp_path / "pipe.zip"
    os.mkfifo(fifo)
    with pytest.raises(OSError, match=f"{fifo}: it is a FIFO"):
        model.save(fifo)
    assert fifo.is_fifo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.zip", "pipe.zip"]  # no temporary file left


def test_a_254_byte_file_name_saves_and_its_killed_temporary_file_is_removed(saved, tmp_path):
    import subprocess

    from sb3_anq.common.save_util import temporary_name

    model, _ = saved
    path = tmp_path / ("m" * 250 + ".zip")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / temporary_name(path.name, int(dead.stdout))
    stale.write_bytes(b"half a model")  # as a save killed mid-write leaves it
    model.save(path)
    assert_same_model(model, ANQ.load(path))
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_a_directory_that_cannot_be_written_names_the_model_path(saved, tmp_path, monkeypatch):
    from sb3_anq.common import save_util

    model, _ = saved
    path = tmp_path / "anq.zip"
    real_open = open

    def refusing(file, *args, **kwargs):
        if ".tmp-" in str(file):
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(save_util, "open", refusing, raising=False)
    with pytest.raises(PermissionError) as error:
        model.save(path)
    assert error.value.filename == str(path) and ".tmp-" not in str(error.value)


def test_another_models_optimizer_state_is_refused_at_load(saved, tmp_path):
    from test_bad_files import members_of, zip_of

    model, path = saved
    other = tiny(policy_kwargs=dict(net_arch=[24, 24, 24], embedding_dim=8))  # as many weights, of other widths
    other.learn(250)
    other.save(tmp_path / "other.zip")
    theirs = dict(members_of((tmp_path / "other.zip").read_bytes()))["policy.optimizer.pth"]
    crafted = tmp_path / "crafted.zip"
    crafted.write_bytes(zip_of([(name, theirs if name == "policy.optimizer.pth" else data)
                                for name, data in members_of(path.read_bytes())]))
    refused(crafted, "policy.optimizer.pth", "another model's")


@pytest.mark.parametrize("kind", ["fifo", "directory", "device", "sparse"])
def test_loading_what_is_not_a_model_file_is_refused_without_reading_it(tmp_path, kind):
    import os
    import pathlib
    import resource

    path = tmp_path / "model.zip"
    if kind == "fifo":
        os.mkfifo(path)  # a read would wait for a writer forever
    elif kind == "directory":
        path.mkdir()
    elif kind == "device":
        path = pathlib.Path("/dev/zero")  # a read would never end
    else:
        with open(path, "wb") as file:  # 3 GiB of nothing, taking no disk
            file.truncate(3 * 2**30)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ValueError, match=f"{path} is not an ANQ model file"):
        ANQ.load(path)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200 * 1024  # KiB: nothing read whole


def test_another_models_sim_encoder_is_refused_not_blamed_on_float_rounding(saved, tmp_path):
    from test_bad_files import members_of, zip_of

    model, path = saved
    other = tiny()
    other.learn(250)  # the same architecture, other weights
    other.save(tmp_path / "other.zip")
    theirs = dict(members_of((tmp_path / "other.zip").read_bytes()))["policy.pth"]
    crafted = tmp_path / "crafted.zip"
    crafted.write_bytes(zip_of([(name, theirs if name == "policy.pth" else data) for name, data in members_of(path.read_bytes())]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning of float rounding: an error naming the member
        message = refused(crafted, "'policy.pth' is not the Sim-Encoder its memory was saved with")
    assert "rounding" not in message

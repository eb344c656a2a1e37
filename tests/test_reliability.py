"""Reliability: bad input gets a clear error, saves never lose data, resumed training is exact.

Everything here runs on tiny models (a few hundred env steps); the long soak run is
``benchmarks/soak.py`` and ``test_soak`` below, marked ``slow`` (run with ``pytest -m slow``).
"""

import hashlib
import io
import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import zipfile

import faiss
import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_anq import ANQ
from sb3_anq.anq.anq import CHECKSUM_MEMBER, MEMORY_MEMBER, STATE_MEMBER

TINY = dict(buffer_size=600, train_freq=200, gradient_steps=2, batch_size=32, n_neighbors=5,
            policy_kwargs=dict(net_arch=[16, 16, 16], embedding_dim=8))
REPO = pathlib.Path(__file__).resolve().parents[1]


class SpacesEnv(gym.Env):
    """An env with the given spaces that returns random observations."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class BadValueAt(gym.Wrapper):
    """Returns ``value`` (NaN or inf) in the observation or the reward at its ``step``-th step."""

    def __init__(self, env, step, where, value=np.nan):
        super().__init__(env)
        self.count, self.bad_step, self.where, self.value = 0, step, where, value

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.count += 1
        if self.count == self.bad_step:
            if self.where == "observation":
                obs = np.full_like(obs, self.value)
            else:
                reward = self.value
        return obs, reward, terminated, truncated, info


BOX3 = spaces.Box(-1, 1, (3,), np.float32)
BOX1 = spaces.Box(-1, 1, (1,), np.float32)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    # Tiny networks gain nothing from a second thread, and on a loaded 2-core machine torch's pool
    # made these runs ~8x slower. Nothing here depends on it: resumption is bit-exact at 2 threads too.
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A small trained model saved once: (model, path)."""
    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **TINY)
    model.learn(400)
    path = tmp_path_factory.mktemp("saved") / "anq.zip"
    model.save(path)
    return model, path


def assert_same_model(a, b):
    """Same memory (every column, the bookkeeping and the serialised index) and the same Sim-Encoder."""
    state_a, state_b = a.memory.state_dict(), b.memory.state_dict()
    assert state_a.keys() == state_b.keys()
    for name in state_a:
        assert np.array_equal(state_a[name], state_b[name]), name
    for (name, p), (_, q) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert th.equal(p, q), name
    assert (a.num_timesteps, a._n_learning_phases) == (b.num_timesteps, b._n_learning_phases)


# ---------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "action_space",
    [spaces.Discrete(3), spaces.MultiDiscrete([2, 3]), spaces.MultiBinary(3), spaces.Dict({"a": BOX1})],
    ids=["Discrete", "MultiDiscrete", "MultiBinary", "Dict"],
)
def test_rejects_non_box_action_spaces_with_a_value_error(action_space):
    # SB3's own check is an AssertionError naming a tuple of classes: ANQ says what to do instead.
    with pytest.raises(ValueError, match=r"needs a gymnasium.spaces.Box action space.*use an algorithm made for them"):
        ANQ("MlpPolicy", SpacesEnv(BOX3, action_space), **TINY)


def test_rejects_a_discrete_env_given_by_name():
    with pytest.raises(ValueError, match=r"Box action space, got Discrete\(2\)"):
        ANQ("MlpPolicy", "CartPole-v1", **TINY)


def test_rejects_unbounded_actions():
    with pytest.raises(ValueError, match="finite action bounds"):
        ANQ("MlpPolicy", SpacesEnv(BOX3, spaces.Box(-np.inf, np.inf, (1,), np.float32)), **TINY)


@pytest.mark.parametrize(
    "observation_space, message",
    [
        (spaces.Box(0, 255, (32, 32, 3), np.uint8), r"does not take image observations \(Box\(0, 255, \(32, 32, 3\)"),
        (spaces.Dict({"a": BOX3}), "FlattenObservation"),
        (spaces.Discrete(4), "one-hot encode"),
    ],
    ids=["image", "Dict", "Discrete"],
)
def test_rejects_unsupported_observation_spaces(observation_space, message):
    with pytest.raises(ValueError, match=message):
        ANQ("MlpPolicy", SpacesEnv(observation_space, BOX1), **TINY)


def test_predict_and_explain_reject_wrong_observations(saved):
    model, _ = saved
    for call in (model.predict, model.explain):
        with pytest.raises(ValueError, match=r"shape \(4,\) does not fit the observation space"):
            call(np.zeros(4, np.float32))
        with pytest.raises(ValueError, match=r"shape \(2, 4\) does not fit"):
            call(np.zeros((2, 4), np.float32))
        with pytest.raises(ValueError, match="must be numeric, got dtype <U"):
            call(np.array(["a", "b", "c"]))
        with pytest.raises(ValueError, match="must be numeric, got dtype object"):
            call(np.array([None, 1.0, 2.0], dtype=object))
        with pytest.raises(ValueError, match="NaN or inf"):
            call(np.array([0.0, np.inf, 0.0], np.float32))
    # what is accepted: any numeric dtype of the right shape
    assert model.predict(np.zeros(3, np.float64), deterministic=True)[0].shape == (1,)
    assert model.explain(np.zeros((2, 3), np.int64))[1].action.shape == (1,)


@pytest.mark.parametrize("where, value", [("reward", np.nan), ("reward", np.inf), ("observation", -np.inf)])
def test_non_finite_values_stop_learning_and_leave_a_loadable_memory(tmp_path, where, value):
    env = DummyVecEnv([lambda: BadValueAt(gym.make("Pendulum-v1"), 250, where, value)])
    model = ANQ("MlpPolicy", env, seed=0, **TINY)
    field = "reward" if where == "reward" else "next observation"
    with pytest.raises(ValueError, match=rf"NaN or infinite {field} at timestep 250 \(env index 0\)"):
        model.learn(400)
    assert len(model.memory) == 249 and model._n_learning_phases == 1  # the phase at 200 ran
    model.save(tmp_path / "after.zip")
    loaded = ANQ.load(tmp_path / "after.zip")
    rows = loaded.memory.get(loaded.memory.live_keys())
    assert len(rows["key"]) == 249
    for name in ("observation", "next_observation", "reward", "q"):
        assert np.isfinite(rows[name]).all(), name
    assert_same_model(model, loaded)


def test_non_finite_value_in_the_second_of_two_envs(tmp_path):
    env = DummyVecEnv([lambda: gym.make("Pendulum-v1"), lambda: BadValueAt(gym.make("Pendulum-v1"), 150, "observation")])
    model = ANQ("MlpPolicy", env, seed=0, **{**TINY, "train_freq": 100})
    # vec step 150 of 2 envs: timesteps 299 (env 0) and 300 (env 1); neither row is written
    with pytest.raises(ValueError, match=r"NaN or infinite next observation at timestep 300 \(env index 1\)"):
        model.learn(600)
    assert len(model.memory) == 2 * 149 and model._n_learning_phases == 1
    rows = model.memory.get(model.memory.live_keys())
    assert np.isfinite(rows["next_observation"]).all() and rows["timestep"].max() == 298
    model.save(tmp_path / "after.zip")
    assert_same_model(model, ANQ.load(tmp_path / "after.zip", env=make_vec_env("Pendulum-v1", n_envs=2)))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_neighbors=0), "n_neighbors must be at least 1"),
        (dict(buffer_size=10, batch_size=32), r"buffer_size \(10\) must be at least batch_size \(32\)"),
        (dict(q_tolerance=-1.0), "q_tolerance must be > 0"),
        (dict(q_tolerance=float("nan")), "q_tolerance must be > 0"),
        (dict(gamma=float("nan")), r"gamma must lie in \[0, 1\)"),
        (dict(noise_std=-1e-3), "noise_std"),
    ],
)
def test_hyperparameters_are_checked_at_construction_and_at_load(saved, kwargs, message):
    _, path = saved
    with pytest.raises(ValueError, match=message):
        ANQ("MlpPolicy", "Pendulum-v1", **{**TINY, **kwargs})
    if "buffer_size" not in kwargs:  # load keeps the saved memory size unless told otherwise
        with pytest.raises(ValueError, match=message):
            ANQ.load(path, **kwargs)


# ---------------------------------------------------------------------------------------- files
SLOW_SAVE = textwrap.dedent(
    """
    import hashlib, sys, time
    from stable_baselines3.common.env_util import make_vec_env
    import sb3_anq.anq.anq as anq_module
    from sb3_anq import ANQ

    path = sys.argv[1]
    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **{tiny})
    model.learn(200)
    model.save(path)
    print("SAVED", hashlib.sha256(open(path, "rb").read()).hexdigest(), model.num_timesteps, flush=True)
    model.learn(200, reset_num_timesteps=False)

    class HalfThenHang:
        # The file object of the temporary file: write half, make it reach the disk, then hang.
        def __init__(self, file):
            self.file = file
        def __enter__(self):
            return self
        def __exit__(self, *exc):
            return self.file.__exit__(*exc)
        def write(self, data):
            self.file.write(data[: len(data) // 2])
            self.file.flush()
            print("HALF", len(data), flush=True)
            time.sleep(120)
        def __getattr__(self, name):
            return getattr(self.file, name)

    anq_module.open = lambda *args, **kwargs: HalfThenHang(open(*args, **kwargs))
    model.save(path)
    """
)


def test_save_is_atomic_when_killed_mid_write(tmp_path):
    path = tmp_path / "anq.zip"
    child = subprocess.Popen(
        [sys.executable, "-c", SLOW_SAVE.replace("{tiny}", repr(TINY)), str(path)],
        stdout=subprocess.PIPE, text=True, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        _, first_hash, first_timesteps = child.stdout.readline().split()
        half, full_size = child.stdout.readline().split()
        assert half == "HALF"
        temps = list(tmp_path.glob(".anq.zip.tmp-*"))
        assert len(temps) == 1 and temps[0].stat().st_size == int(full_size) // 2  # the second save is mid-write
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
        child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    # The previous file is untouched and loads; the half-written temporary file is left beside it,
    # hidden, and neither load nor the next save trips over it.
    assert hashlib.sha256(path.read_bytes()).hexdigest() == first_hash
    loaded = ANQ.load(path)
    assert loaded.num_timesteps == int(first_timesteps) == len(loaded.memory)
    loaded.save(path)
    assert ANQ.load(path).num_timesteps == int(first_timesteps)
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == ["anq.zip"]


def test_failed_save_leaves_the_previous_file_and_no_temporary_file(saved, tmp_path, monkeypatch):
    model, original = saved
    path = tmp_path / "anq.zip"
    path.write_bytes(original.read_bytes())

    def disk_full(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("sb3_anq.anq.anq.os.fsync", disk_full)
    with pytest.raises(OSError, match="No space left"):
        model.save(path)
    assert path.read_bytes() == original.read_bytes()
    assert [p.name for p in tmp_path.iterdir()] == ["anq.zip"]


def _rewrite(path, out, **replace):
    """Copy the zip at ``path`` to ``out``, replacing the named members' bytes (CRCs recomputed)."""
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            dst.writestr(info, replace.get(info.filename, src.read(info.filename)))
    return out


def test_load_rejects_truncated_random_empty_and_foreign_files(saved, tmp_path):
    _, path = saved
    raw = path.read_bytes()
    for fraction in (0.0, 0.1, 0.5, 0.9, 0.999):
        (tmp_path / "truncated.zip").write_bytes(raw[: int(len(raw) * fraction)])
        with pytest.raises(ValueError, match="not a readable zip archive"):
            ANQ.load(tmp_path / "truncated.zip")
    (tmp_path / "random.zip").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match="not a readable zip archive"):
        ANQ.load(tmp_path / "random.zip")
    SAC("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8])).save(tmp_path / "sac.zip")
    with pytest.raises(ValueError, match=r"not an ANQ model file: it lacks \['anq_memory.npz'"):
        ANQ.load(tmp_path / "sac.zip")
    with pytest.raises(FileNotFoundError, match="no ANQ model"):
        ANQ.load(tmp_path / "missing.zip")


def test_load_never_gives_a_silently_wrong_model_from_a_flipped_byte(saved, tmp_path):
    model, path = saved
    raw = path.read_bytes()
    with zipfile.ZipFile(path) as archive:
        # the middle of every member's data: the content itself, which must never load
        contents = [info.header_offset + 30 + len(info.filename) + info.compress_size // 2 for info in archive.infolist()]
        # each local header's CRC and bytes of the central directory: these may carry nothing
        others = [info.header_offset + 14 for info in archive.infolist()] + [0, len(raw) - 10, len(raw) - 60]
    for position in contents + others:
        damaged = bytearray(raw)
        damaged[position] ^= 0x5A
        (tmp_path / "damaged.zip").write_bytes(bytes(damaged))
        try:
            loaded = ANQ.load(tmp_path / "damaged.zip")
        except ValueError as error:
            assert str(tmp_path / "damaged.zip") in str(error)
        else:
            assert position in others, f"a flipped byte at {position} of the content loaded"
            assert_same_model(model, loaded)  # whatever loads is the saved model, whole


def test_memory_checksum_is_verified(saved, tmp_path):
    _, path = saved
    with zipfile.ZipFile(path) as archive:
        memory = bytearray(archive.read(MEMORY_MEMBER))
    memory[len(memory) // 2] ^= 0x01  # the zip CRC is recomputed by _rewrite: only the SHA-256 can tell
    _rewrite(path, tmp_path / "bad.zip", **{MEMORY_MEMBER: bytes(memory)})
    with pytest.raises(ValueError, match="does not match its SHA-256 checksum"):
        ANQ.load(tmp_path / "bad.zip")


def test_load_rejects_other_format_versions(saved, tmp_path):
    _, path = saved
    with zipfile.ZipFile(path) as archive:
        state = json.loads(archive.read(STATE_MEMBER))
        memory = dict(np.load(io.BytesIO(archive.read(MEMORY_MEMBER))))
    _rewrite(path, tmp_path / "v2.zip", **{STATE_MEMBER: json.dumps({**state, "format_version": 2})})
    with pytest.raises(ValueError, match="written in ANQ file format 2; this sb3-anq reads format 1 only"):
        ANQ.load(tmp_path / "v2.zip")
    buffer = io.BytesIO()
    np.savez(buffer, **{**memory, "format_version": np.array(7)})
    data = buffer.getvalue()
    _rewrite(path, tmp_path / "m7.zip", **{MEMORY_MEMBER: data, CHECKSUM_MEMBER: hashlib.sha256(data).hexdigest()})
    with pytest.raises(ValueError, match="its memory does not fit this model: memory format version 7 is not supported"):
        ANQ.load(tmp_path / "m7.zip")


def test_load_rejects_an_env_whose_spaces_differ(saved):
    _, path = saved
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        ANQ.load(path, env=make_vec_env("InvertedPendulum-v4", n_envs=1))
    # same shapes, other bounds: the stored actions would mean something else
    rescaled = make_vec_env("Pendulum-v1", n_envs=1, wrapper_class=gym.wrappers.RescaleAction,
                            wrapper_kwargs=dict(min_action=-1.0, max_action=1.0))
    with pytest.raises(ValueError, match="Action spaces do not match"):
        ANQ.load(path, env=rescaled)
    with pytest.raises(ValueError, match="Box action space"):
        ANQ.load(path, env=SpacesEnv(BOX3, spaces.Discrete(2)))
    with pytest.raises(ValueError, match="its memory does not fit this model.*buffer_size at least as large"):
        ANQ.load(path, buffer_size=100)


# ---------------------------------------------------------------------------------------- resumption
@pytest.mark.parametrize("n_envs", [1, 2])
def test_resumed_training_is_bit_exact(tmp_path, n_envs):
    """learn(N); save; load; learn(M) == learn(N + M): memory, index, q, Sim-Encoder, Adam, actions."""
    kwargs = {**TINY, "train_freq": 200 // n_envs, "learning_starts": 50}
    n_steps, m_steps = 400, 400  # 800 rows in a 600-row memory: the ring wraps after the resumption

    obs = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
    whole = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0), seed=0, **kwargs)
    whole.learn(n_steps + m_steps)
    whole_noisy = whole.predict(obs, deterministic=False)[0]  # the noise: the global RNG goes on alike

    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)  # the same env object goes on after load
    ANQ("MlpPolicy", env, seed=0, **kwargs).learn(n_steps).save(tmp_path / "half.zip")
    resumed = ANQ.load(tmp_path / "half.zip", env=env, force_reset=False)
    resumed.learn(m_steps, reset_num_timesteps=False)
    resumed_noisy = resumed.predict(obs, deterministic=False)[0]

    assert whole.num_timesteps == resumed.num_timesteps == n_steps + m_steps
    assert whole._n_learning_phases == resumed._n_learning_phases == 4
    assert_same_model(whole, resumed)
    for a, b in zip(whole.policy.optimizer.state_dict()["state"].values(),
                    resumed.policy.optimizer.state_dict()["state"].values()):
        assert all(th.equal(a[name], b[name]) for name in a)
    assert np.array_equal(whole.predict(obs, deterministic=True)[0], resumed.predict(obs, deterministic=True)[0])
    assert np.array_equal(whole_noisy, resumed_noisy)


def test_hnsw_build_is_deterministic_with_several_threads():
    """Why resumption can be bit-exact with OpenMP on: FAISS builds the same graph every time."""
    x = np.random.default_rng(0).normal(size=(3000, 8)).astype(np.float32)
    faiss.normalize_L2(x)
    threads = faiss.omp_get_max_threads()
    graphs = []
    try:
        for n_threads in (2, 2, 1):
            faiss.omp_set_num_threads(n_threads)
            index = faiss.IndexHNSWFlat(8, 16, faiss.METRIC_INNER_PRODUCT)
            index.add(x)
            graphs.append(faiss.serialize_index(index).tobytes())
    finally:
        faiss.omp_set_num_threads(threads)
    assert graphs[0] == graphs[1] == graphs[2]


# ---------------------------------------------------------------------------------------- soak
@pytest.mark.slow
def test_soak():
    """200k steps into a 20k-row memory: resident memory stays flat once full, every phase completes."""
    from benchmarks.soak import soak

    result = soak(n_timesteps=200_000, buffer_size=20_000, train_freq=2_000)
    assert result["learning_phases"] == result["expected_learning_phases"]
    assert result["rss_growth_after_full_mib"] < 50, result

"""Saving and loading, in the shape of SB3's tests/test_save_load.py: save, load and continue, with
and without an env; the replay buffer (the memory) on its own; atomic writes; damaged, foreign or
other-version files refused with a clear error or loaded whole (the crafted-file corpus, bombs, a full
disk: ``test_bad_files.py``); bit-exact resumption."""

import hashlib
import io
import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import warnings
import zipfile

import faiss
import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import SMALL, TINY, SpacesEnv, assert_same_model
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize

from sb3_anq import ANQ
from sb3_anq.common.noise import DecayingGaussianActionNoise
from sb3_anq.common.save_util import CHECKSUM_MEMBER, MEMORY_MEMBER, STATE_MEMBER
from sb3_anq.memory.npz import read_memory_arrays

REPO = pathlib.Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------- round trips
def test_save_load_round_trip(tmp_path):
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(1_000)
    model.save(tmp_path / "anq")
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*differ")
        loaded = ANQ.load(tmp_path / "anq", env=make_vec_env("Pendulum-v1", n_envs=1))
    obs = np.random.default_rng(0).normal(size=(5_000, 3)).astype(np.float32)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert [e.chosen.key for e in loaded.explain(obs[:500])] == [e.chosen.key for e in model.explain(obs[:500])]
    assert_same_model(model, loaded)
    assert len(loaded.memory) == len(model.memory)
    np.testing.assert_array_equal(loaded.memory.get(model.memory.live_keys())["q"],
                                  model.memory.get(model.memory.live_keys())["q"])
    loaded.learn(500, reset_num_timesteps=False)
    assert loaded.num_timesteps == 1_500 and len(loaded.memory) == 1_500 and loaded._n_learning_phases == 3


def test_save_and_load_replay_buffer_relinks_policy(tmp_path):
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    model.learn(1_000)
    model.save_replay_buffer(tmp_path / "memory.pkl")
    fresh = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
    fresh.load_replay_buffer(tmp_path / "memory.pkl")
    assert fresh.policy.memory is fresh.memory and len(fresh.memory) == 1_000 and fresh.memory.is_indexed


def test_load_without_env_predicts_and_explains_the_same(saved):
    model, path = saved
    loaded = ANQ.load(path)  # no env: predict, explain and evaluation still work
    assert loaded.get_env() is None
    obs = np.random.default_rng(1).normal(size=(300, 3)).astype(np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert [e.chosen.key for e in loaded.explain(obs[:20])] == [e.chosen.key for e in model.explain(obs[:20])]
    reward, _ = evaluate_policy(loaded, make_vec_env("Pendulum-v1", n_envs=1, seed=3), n_eval_episodes=1)
    assert np.isfinite(reward)


def test_set_env_after_load_and_continue(saved):
    _, path = saved
    loaded = ANQ.load(path)
    loaded.set_env(make_vec_env("Pendulum-v1", n_envs=1, seed=5))
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.num_timesteps == 600 and loaded._n_learning_phases == 3 and len(loaded.memory) == 600


def test_embeddings_the_encoder_does_not_give_again_are_stored(tmp_path):
    """With VecNormalize the encoder saw normalised inputs, whose statistics have moved since: the file keeps them."""
    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    model = ANQ("MlpPolicy", env, seed=0, **TINY).learn(300)
    model.save(tmp_path / "normalized.zip")
    with zipfile.ZipFile(tmp_path / "normalized.zip") as archive:
        assert "embeddings_high_bytes" in read_memory_arrays(archive.read(MEMORY_MEMBER))
    assert_same_model(model, ANQ.load(tmp_path / "normalized.zip"))


def test_store_embeddings_keeps_them_in_the_file(saved, tmp_path):
    """For a model to be moved to another device: the embeddings stored, not computed again at load."""
    model, _ = saved
    model.save(tmp_path / "full.zip", store_embeddings=True)
    with zipfile.ZipFile(tmp_path / "full.zip") as archive:
        memory = read_memory_arrays(archive.read(MEMORY_MEMBER))
    assert "embeddings_high_bytes" in memory and "embeddings_crc32" not in memory
    assert_same_model(model, ANQ.load(tmp_path / "full.zip"))


def test_embeddings_that_differ_at_load_are_said(saved, tmp_path):
    """Another CPU or torch version may round the Sim-Encoder's output otherwise than the saving one did:
    load says so and goes on with the embeddings computed here; every stored value loads as saved."""
    model, path = saved
    with zipfile.ZipFile(path) as archive:
        memory = dict(read_memory_arrays(archive.read(MEMORY_MEMBER)))
    assert "embeddings_crc32" in memory and "embeddings_high_bytes" not in memory
    buffer = io.BytesIO()
    np.savez(buffer, **{**memory, "embeddings_crc32": np.array(int(memory["embeddings_crc32"]) ^ 1)})
    data = buffer.getvalue()
    _rewrite(path, tmp_path / "other.zip", **{MEMORY_MEMBER: data, CHECKSUM_MEMBER: hashlib.sha256(data).hexdigest()})
    with pytest.warns(UserWarning, match="the embeddings the Sim-Encoder computes here differ from those saved"):
        loaded = ANQ.load(tmp_path / "other.zip")
    assert loaded.memory.is_indexed
    keys = model.memory.live_keys()
    for field, value in model.memory.get(keys).items():
        np.testing.assert_array_equal(loaded.memory.get(keys)[field], value, err_msg=field)


def test_load_leaves_the_global_random_state_alone(tmp_path):
    model = ANQ("MlpPolicy", "Pendulum-v1", **TINY)  # seed=None: SB3 reseeds nothing at load either
    model.learn(400)
    model.save(tmp_path / "unseeded.zip")
    np.random.seed(7)
    th.manual_seed(7)
    numpy_before, torch_before = np.random.get_state(), th.get_rng_state()
    loaded = ANQ.load(tmp_path / "unseeded.zip")
    numpy_after = np.random.get_state()
    assert np.array_equal(numpy_after[1], numpy_before[1]) and numpy_after[2] == numpy_before[2]
    assert th.equal(th.get_rng_state(), torch_before)
    assert np.random.random() == np.random.RandomState(7).random()  # the user's next draw is the one they seeded
    assert loaded._noise_rng.bit_generator.state == model._noise_rng.bit_generator.state  # ANQ's own: restored


def test_trajectory_bound_and_noise_decay_survive_save_load(tmp_path):
    noise = DecayingGaussianActionNoise(np.zeros(1), np.full(1, 0.2), final_sigma=0.0)
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, q_lower_bound="trajectory", action_noise=noise, **SMALL)
    model.learn(1_000)
    model.save(tmp_path / "m.zip")
    loaded = ANQ.load(tmp_path / "m.zip")
    assert loaded.q_lower_bound == "trajectory" and isinstance(loaded.action_noise, DecayingGaussianActionNoise)
    assert np.allclose(loaded.action_noise.sigma, 0.0, atol=1e-6) and loaded.action_noise.final_sigma == 0.0


def test_a_model_with_the_elite_regression_acts_the_same_after_load(tmp_path):
    rule = {"acting_rule": "elite", "acting_rule_kwargs": {"elite_episodes": 2, "elite_neighbors": 6}}
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **{**TINY, "policy_kwargs": {**TINY["policy_kwargs"], **rule}})
    model.learn(800)
    model.save(tmp_path / "elite.zip")
    loaded = ANQ.load(tmp_path / "elite.zip")
    assert loaded.policy.acting_rule_kwargs == rule["acting_rule_kwargs"] and loaded.acting_rule.elite_neighbors == 6
    assert np.array_equal(loaded.acting_rule.elite.keys, model.acting_rule.elite.keys)
    assert np.array_equal(loaded.acting_rule.following, model.acting_rule.following)
    assert loaded._rule_rng.bit_generator.state == model._rule_rng.bit_generator.state
    obs = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert [e.to_dict() for e in loaded.explain(obs)] == [e.to_dict() for e in model.explain(obs)]
    assert not hasattr(model, "_acting_rule_state") and not hasattr(loaded, "_acting_rule_state")


# ---------------------------------------------------------------------------------------- files
SLOW_SAVE = textwrap.dedent(
    """
    import hashlib, sys, time
    from stable_baselines3.common.env_util import make_vec_env
    import sb3_anq.common.save_util as save_util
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

    save_util.open = lambda *args, **kwargs: HalfThenHang(open(*args, **kwargs))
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
    # hidden, until the next load or save of the same path removes it (its process is gone).
    assert hashlib.sha256(path.read_bytes()).hexdigest() == first_hash
    assert len(list(tmp_path.glob(".anq.zip.tmp-*"))) == 1
    loaded = ANQ.load(path)
    assert loaded.num_timesteps == int(first_timesteps) == len(loaded.memory)
    assert [p.name for p in tmp_path.iterdir()] == ["anq.zip"]
    loaded.save(path)
    assert ANQ.load(path).num_timesteps == int(first_timesteps)
    assert [p.name for p in tmp_path.iterdir()] == ["anq.zip"]


def test_failed_save_leaves_the_previous_file_and_no_temporary_file(saved, tmp_path, monkeypatch):
    model, original = saved
    path = tmp_path / "anq.zip"
    path.write_bytes(original.read_bytes())

    def disk_full(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("sb3_anq.common.save_util.os.fsync", disk_full)
    with pytest.raises(OSError, match=r"No space left on device: '.*anq.zip'"):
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
    with pytest.raises(ValueError, match="its member anq_memory.npz does not match its SHA-256 checksum"):
        ANQ.load(tmp_path / "bad.zip")


def test_load_rejects_other_format_versions(saved, tmp_path):
    _, path = saved
    with zipfile.ZipFile(path) as archive:
        state = json.loads(archive.read(STATE_MEMBER))
        memory = dict(read_memory_arrays(archive.read(MEMORY_MEMBER)))
    _rewrite(path, tmp_path / "v3.zip", **{STATE_MEMBER: json.dumps({**state, "format_version": 3})})
    with pytest.raises(ValueError, match=r"v3.zip: it is written in ANQ file format 3 \(anq_state.json\); this sb3-anq reads format 2 only"):
        ANQ.load(tmp_path / "v3.zip")
    buffer = io.BytesIO()
    np.savez(buffer, **{**memory, "format_version": np.array(7)})
    data = buffer.getvalue()
    _rewrite(path, tmp_path / "m7.zip", **{MEMORY_MEMBER: data, CHECKSUM_MEMBER: hashlib.sha256(data).hexdigest()})
    with pytest.raises(ValueError, match=r"m7.zip: its memory \(anq_memory.npz\) is damaged or does not fit this model: its arrays are of layout 7; this sb3-anq reads layout 2"):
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
        ANQ.load(path, env=SpacesEnv(spaces.Box(-1, 1, (3,), np.float32), spaces.Discrete(2)))
    with pytest.raises(ValueError, match=r"its memory \(anq_memory.npz\) is damaged or does not fit this model.*buffer_size at least as large"):
        ANQ.load(path, buffer_size=100)


# ---------------------------------------------------------------------------------------- resumption
ELITE = {"policy_kwargs": {**TINY["policy_kwargs"], "acting_rule": "elite", "acting_rule_kwargs": {"elite_episodes": 2}}}


@pytest.mark.parametrize("n_envs, n_steps, extra", [(1, 400, {}), (2, 400, {}), (1, 700, {}), (2, 400, ELITE)],
                         ids=["1env", "2envs", "wrapped-before-save", "elite"])
def test_resumed_training_is_bit_exact(tmp_path, n_envs, n_steps, extra):
    """learn(N); save; load; learn(M) == learn(N + M): memory, index, q, Sim-Encoder, Adam, actions. 800 rows
    in a 600-row memory: the ring wraps after the resumption, or (N = 700) between the last phase and the save."""
    kwargs = {**TINY, "train_freq": 200 // n_envs, "learning_starts": 50, **extra}
    m_steps = 800 - n_steps

    obs = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
    whole = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0), seed=0, **kwargs)
    whole.learn(n_steps + m_steps)
    whole_noisy = whole.predict(obs, deterministic=False)[0]  # the noise: the global RNG goes on alike

    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)  # the same env object goes on after load
    ANQ("MlpPolicy", env, seed=0, **kwargs).learn(n_steps).save(tmp_path / "half.zip")
    resumed = ANQ.load(tmp_path / "half.zip", env=env, force_reset=False)
    resumed.learn(m_steps, reset_num_timesteps=False)
    resumed_noisy = resumed.predict(obs, deterministic=False)[0]

    assert whole.num_timesteps == resumed.num_timesteps == 800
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

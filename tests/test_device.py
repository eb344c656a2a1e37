"""Devices: the same code on the CPU (this machine) and on CUDA where there is one."""

import warnings

import numpy as np
import pytest
import torch as th

from sb3_anq import ANQ


def _learn(device: str) -> ANQ:
    model = ANQ("MlpPolicy", "Pendulum-v1", buffer_size=2000, train_freq=300, gradient_steps=5, batch_size=64,
                device=device, seed=0)
    model.learn(700)
    return model


def test_auto_device_falls_back_to_the_cpu_without_warnings():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = _learn("auto")
    expected = "cuda" if th.cuda.is_available() else "cpu"
    assert model.device.type == expected
    assert model.policy.encoder.obs_mean.device.type == expected
    ours = [w for w in caught if not issubclass(w.category, DeprecationWarning)]
    assert ours == [], [f"{w.category.__name__}: {w.message}" for w in ours]


def test_torch_path_of_embed_equals_the_numpy_path():
    """The batch path that a CUDA encoder takes (torch, on the encoder's device) computes the same embeddings."""
    model = _learn("cpu")
    obs = model.memory.observations[:50]
    numpy_emb = model.policy.embed(obs)
    model.policy._numpy_forward = False  # what embed decides for an encoder on a GPU
    np.testing.assert_allclose(model.policy.embed(obs), numpy_emb, atol=1e-5)


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_learns_saves_and_loads(tmp_path):
    model = _learn("cuda")
    assert model.policy.encoder.obs_mean.is_cuda
    obs = model.memory.observations[:20]
    cpu_copy = ANQ.load(_saved(model, tmp_path), device="cpu")
    np.testing.assert_allclose(cpu_copy.policy.embed(obs), model.policy.embed(obs), atol=1e-4)
    action, _ = model.predict(obs[0], deterministic=True)
    assert action.shape == model.action_space.shape


def _saved(model: ANQ, tmp_path) -> str:
    path = str(tmp_path / "anq_cuda")
    model.save(path)
    return path

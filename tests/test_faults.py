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

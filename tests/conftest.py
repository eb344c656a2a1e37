"""Settings shared by the whole suite: one thread per library, the small presets, a saved model."""

import os

# Two cores on the CI machine: one thread each for torch and FAISS keeps them from oversubscribing
# the cores (OpenMP threads spinning against each other made tests several times slower).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import faiss  # noqa: E402
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)
faiss.omp_set_num_threads(1)

#: The small preset: a learning phase every 500 steps on a 5,000-row memory, a small Sim-Encoder.
SMALL = dict(buffer_size=5_000, train_freq=500, gradient_steps=5, batch_size=64,
             policy_kwargs=dict(net_arch=[32, 32, 32], embedding_dim=16))
#: Smaller still, for the many short runs of the file and bad-input tests.
TINY = dict(buffer_size=600, train_freq=200, gradient_steps=2, batch_size=32, n_neighbors=5,
            policy_kwargs=dict(net_arch=[16, 16, 16], embedding_dim=8))


@pytest.fixture(scope="session")
def saved(tmp_path_factory):
    """A small trained Pendulum model saved once: ``(model, path)``. Read it; do not change it."""
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_anq import ANQ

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
        assert torch.equal(p, q), name
    assert (a.num_timesteps, a._n_learning_phases) == (b.num_timesteps, b._n_learning_phases)


class SpacesEnv(gym.Env):
    """An env with the given spaces that returns random observations."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}

"""
Refactoring changes no result: fixed small training runs give bit-identical deterministic actions,
chosen rows, q values and embeddings to those recorded in ``tests/data/identity.npz``.

Every change meant to change results records it again (``python -m tests.test_identity``) and says
so in its commit; the file now was recorded at commit 701812f, before the acting-rule seam, so the
redesign is checked against the code before it. Float kernels differ between CPU models (AVX2 against
AVX-512 paths in numpy, torch and FAISS), so the comparison runs only on the CPU model that recorded the
file; elsewhere it is skipped and says why.
"""

from __future__ import annotations

import pathlib
import platform

import numpy as np
import pytest

from sb3_anq import ANQ
from sb3_anq.common.noise import DecayingGaussianActionNoise

DATA = pathlib.Path(__file__).parent / "data" / "identity.npz"

#: Four runs, each with several learning phases: the paper's defaults (scaled down) on Pendulum-v1,
#: the tuned Hopper entry's levers (trajectory bound, noise decay, normalised inputs) on Hopper-v4,
#: and each of the two with the elite acting rule (the nearest elite row; the regression over 16).
_ENCODER = dict(net_arch=[64, 64, 64], embedding_dim=16)
_HOPPER = dict(buffer_size=2_500, train_freq=1_000, gradient_steps=10, batch_size=64, q_lower_bound="trajectory",
               normalize_observations=True, policy_kwargs=_ENCODER)
RUNS = {
    "pendulum": ("Pendulum-v1", 3_000, dict(buffer_size=5_000, train_freq=1_000, gradient_steps=10, batch_size=64,
                                            policy_kwargs=_ENCODER)),
    "hopper": ("Hopper-v4", 3_000, _HOPPER),
    "pendulum-elite": ("Pendulum-v1", 3_000, dict(buffer_size=5_000, train_freq=1_000, gradient_steps=10, batch_size=64,
                                                  policy_kwargs=dict(_ENCODER, acting_rule="elite",
                                                                     acting_rule_kwargs=dict(elite_episodes=3)))),
    "hopper-elite": ("Hopper-v4", 4_000, dict(_HOPPER, policy_kwargs=dict(
        _ENCODER, acting_rule="elite", acting_rule_kwargs=dict(elite_episodes=5, elite_neighbors=16)))),
}


def cpu_model() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run(name: str) -> dict[str, np.ndarray]:
    import faiss
    import torch

    torch.set_num_threads(1)
    faiss.omp_set_num_threads(1)
    env_id, steps, kwargs = RUNS[name]
    if env_id.startswith("Hopper"):  # sigma 0.1 decayed to 0 over the budget (3 action dimensions)
        kwargs = dict(kwargs, action_noise=DecayingGaussianActionNoise(np.zeros(3), np.full(3, 0.1), final_sigma=0.0))
    model = ANQ("MlpPolicy", env_id, seed=0, **kwargs)
    model.learn(steps)
    memory = model.memory
    keys = memory.live_keys()
    rows = memory.get(keys)
    queries = np.concatenate([rows["observation"][::7], rows["next_observation"][::11]])
    actions, _ = model.predict(queries, deterministic=True)
    chosen = model.policy.choose(queries).chosen
    explored, _ = model.predict(queries[:50], deterministic=False)  # the exploring policy: noise (and the elite's draw)
    return {"keys": keys, "q": rows["q"], "embeddings": rows["embedding"], "actions": actions, "chosen": chosen,
            "explored": explored}


@pytest.mark.skipif(not DATA.exists(), reason="no recorded identity data")
@pytest.mark.parametrize("name", sorted(RUNS))
def test_redesign_gives_bit_identical_runs(name):
    recorded = np.load(DATA)
    if str(recorded["cpu"]) != cpu_model():
        pytest.skip(f"identity data recorded on {recorded['cpu']}, this CPU is {cpu_model()}: float kernels differ")
    now = run(name)
    for field, value in now.items():
        np.testing.assert_array_equal(value, recorded[f"{name}/{field}"], err_msg=f"{name}: {field} changed")


if __name__ == "__main__":
    out = {"cpu": np.array(cpu_model())}
    for run_name in RUNS:
        for field, value in run(run_name).items():
            out[f"{run_name}/{field}"] = value
    np.savez_compressed(DATA, **out)
    print(f"wrote {DATA}: {sorted(out)}")

"""
Refactoring changes no result: fixed small training runs give bit-identical deterministic actions,
chosen rows, q values and embeddings (and ARS's correction M) to those recorded in ``tests/data/identity*.npz``.

Float kernels differ between CPU models (AVX2 against AVX-512 paths in numpy, torch and FAISS), so a
file holds the runs of one CPU model and a run is compared only against a file of the CPU running it;
elsewhere it is skipped and says why. ``identity.npz`` (an Intel Xeon) was recorded at commit 701812f,
before the acting-rule seam, and holds no ``elite_ars`` run; ``identity-amd-epyc.npz`` holds every run,
recorded at commit 11bc4e7, before the acting rules were told of episode ends by the algorithm, and again
(the same runs, the ``elite_ars`` ones changed) when ``elite_ars`` began to run its pairs without noise
and to regress the elite's actions less the correction they were taken with.

Every change meant to change results records them again (``python -m tests.test_identity FILE`` writes
the runs of this CPU to ``tests/data/FILE``) and says so in its commit.
"""

from __future__ import annotations

import pathlib
import platform
import sys

import numpy as np
import pytest

from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ
from sb3_anq.common.noise import DecayingGaussianActionNoise

DATA = pathlib.Path(__file__).parent / "data"

#: Four runs, each with several learning phases: the paper's defaults (scaled down) on Pendulum-v1,
#: the tuned Hopper entry's levers (trajectory bound, noise decay, normalised inputs) on Hopper-v4,
#: each of the two with the elite acting rule (the nearest elite row; the regression over 16), and with
#: the elite's ARS correction (batches small enough that M is updated several times), once on two envs.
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
    "pendulum-elite-ars": ("Pendulum-v1", 4_000, dict(buffer_size=5_000, train_freq=1_000, gradient_steps=10, batch_size=64,
                                                      policy_kwargs=dict(_ENCODER, acting_rule="elite_ars", acting_rule_kwargs=dict(
                                                          elite_episodes=3, elite_neighbors=4, n_directions=2, top_directions=1,
                                                          step_size=0.05)))),
    "pendulum-elite-ars-2envs": ("Pendulum-v1", 6_000, dict(n_envs=2, buffer_size=5_000, train_freq=500, gradient_steps=10,
                                                            batch_size=64, policy_kwargs=dict(
                                                                _ENCODER, acting_rule="elite_ars", acting_rule_kwargs=dict(
                                                                    elite_episodes=3, elite_neighbors=4, n_directions=2,
                                                                    top_directions=1, step_size=0.05, elite_fraction=0.5)))),
    "hopper-elite-ars": ("Hopper-v4", 4_000, dict(_HOPPER, policy_kwargs=dict(
        _ENCODER, acting_rule="elite_ars", acting_rule_kwargs=dict(elite_episodes=5, elite_neighbors=16, n_directions=4,
                                                                   top_directions=2)))),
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
    kwargs = dict(kwargs)
    n_envs = kwargs.pop("n_envs", 1)
    if env_id.startswith("Hopper"):  # sigma 0.1 decayed to 0 over the budget (3 action dimensions)
        kwargs = dict(kwargs, action_noise=DecayingGaussianActionNoise(np.zeros(3), np.full(3, 0.1), final_sigma=0.0))
    model = ANQ("MlpPolicy", env_id if n_envs == 1 else make_vec_env(env_id, n_envs=n_envs), seed=0, **kwargs)
    model.learn(steps)
    memory = model.memory
    keys = memory.live_keys()
    rows = memory.get(keys)
    queries = np.concatenate([rows["observation"][::7], rows["next_observation"][::11]])
    actions, _ = model.predict(queries, deterministic=True)
    chosen = model.policy.choose(queries).chosen
    explored, _ = model.predict(queries[:50], deterministic=False)  # the exploring policy: noise (and the elite's draw)
    out = {"keys": keys, "q": rows["q"], "embeddings": rows["embedding"], "actions": actions, "chosen": chosen,
           "explored": explored}
    rule = model.acting_rule
    if getattr(rule, "correction", None) is not None:  # elite_ars: M and how many ARS steps made it
        out.update(correction=rule.correction, ars_updates=np.array(rule.updates))
    return out


def recorded_runs(name: str) -> dict[str, np.ndarray]:
    """The fields of run ``name`` recorded on this CPU model; skips where no file of this CPU holds it."""
    files = sorted(DATA.glob("identity*.npz"))
    cpus = []
    for path in files:
        with np.load(path) as recorded:
            cpus.append(str(recorded["cpu"]))
            if cpus[-1] == cpu_model() and f"{name}/keys" in recorded:
                return {field: recorded[f"{name}/{field}"] for field in
                        {key.split("/", 1)[1] for key in recorded.files if key.startswith(f"{name}/")}}
    pytest.skip(f"{name}: no identity data recorded on this CPU ({cpu_model()}; recorded on {sorted(set(cpus))}): "
                "float kernels differ between CPU models")


@pytest.mark.parametrize("name", sorted(RUNS))
def test_redesign_gives_bit_identical_runs(name):
    recorded = recorded_runs(name)
    now = run(name)
    assert sorted(now) == sorted(recorded), f"{name}: the recorded fields differ"
    for field, value in now.items():
        np.testing.assert_array_equal(value, recorded[field], err_msg=f"{name}: {field} changed")


if __name__ == "__main__":
    target = DATA / (sys.argv[1] if len(sys.argv) > 1 else "identity.npz")
    out = {"cpu": np.array(cpu_model())}
    for run_name in RUNS:
        for field, value in run(run_name).items():
            out[f"{run_name}/{field}"] = value
    np.savez_compressed(target, **out)
    print(f"wrote {target}: {sorted(out)}")

"""``research.ars_offset.OffsetARS`` keeps its behaviour: a short Pendulum run gives the M and the actions recorded."""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

from sb3_anq import ANQ

DATA = pathlib.Path(__file__).parent / "data" / "ars_offset.npz"
SETTINGS = dict(buffer_size=5_000, train_freq=1_000, gradient_steps=10, batch_size=64, policy_kwargs=dict(
    net_arch=[64, 64, 64], embedding_dim=16, acting_rule="research.ars_offset.OffsetARS", acting_rule_kwargs=dict(
        elite_episodes=3, elite_neighbors=4, n_directions=2, top_directions=1, step_size=0.05,
        alive_bonus_offset=-1.0, noise_free_pairs=True)))


def cpu_model() -> str:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return ""


def run() -> dict[str, np.ndarray]:
    import faiss
    import torch

    torch.set_num_threads(1)
    faiss.omp_set_num_threads(1)
    model = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SETTINGS)
    model.learn(4_000)
    queries = model.memory.get(model.memory.live_keys())["observation"][::13]
    rule = model.acting_rule
    return {"correction": rule.correction, "ars_updates": np.array(rule.updates),
            "actions": model.predict(queries, deterministic=True)[0], "explored": model.predict(queries[:50])[0]}


def test_offset_ars_runs_as_recorded():
    if not DATA.exists():
        pytest.skip(f"no recorded run ({DATA})")
    recorded = np.load(DATA)
    if str(recorded["cpu"]) != cpu_model():
        pytest.skip(f"recorded on {recorded['cpu']}, this CPU is {cpu_model()}: float kernels differ")
    now = run()
    assert int(now["ars_updates"]) >= 1
    for field, value in now.items():
        np.testing.assert_array_equal(value, recorded[field], err_msg=f"{field} changed")


if __name__ == "__main__":  # record: python research/tests/test_ars_offset.py
    np.savez_compressed(DATA, cpu=np.array(cpu_model()), **run())
    print(f"wrote {DATA}", file=sys.stderr)

"""
Probe R of issue 17 (not project code): the memory's keys are the standardised raw observations
instead of the Sim-Encoder's embeddings ("what the encoder makes neighbours").

At each learning phase the memory's observation mean and std are taken; a state's key is the
standardised observation z = (s - mean) / std, scaled u = z / R_SCALE and lifted onto the unit
sphere by the inverse stereographic projection p(u) = (2u, |u|^2 - 1) / (|u|^2 + 1). The chord
distance is then |p(u1) - p(u2)| = 2 |u1 - u2| / sqrt((1 + |u1|^2)(1 + |u2|^2)): locally the
Euclidean distance of the standardised observations (distortion ~5% at R_SCALE 10 for Hopper's
11 standardised dimensions), so the landed cosine HNSW index, search, backup and choice run
unchanged on it. The encoder is still trained (unused). Everything else is the landed ANQ.

R_SCALE (10).
"""
from __future__ import annotations

import os

import numpy as np

import sb3_anq.anq.anq as anq_module
import sb3_anq.anq.policies as policies

R_SCALE = float(os.environ.get("R_SCALE", "10"))


def install() -> None:
    orig_train = anq_module.ANQ.train
    orig_embed = policies.ANQPolicy.embed

    def train(self, gradient_steps, batch_size=512):
        memory = self.replay_buffer
        obs = self._encoder_inputs(memory.observations[memory.live_keys() % memory.capacity]).astype(np.float64)
        self.policy._raw_stats = (obs.mean(0), obs.std(0) + 1e-6)
        orig_train(self, gradient_steps, batch_size)

    def embed(self, observations, batch_size=8192):
        stats = getattr(self, "_raw_stats", None)
        if stats is None:
            return orig_embed(self, observations, batch_size)
        x = np.asarray(observations, dtype=np.float64).reshape(-1, self.obs_dim)
        u = (x - stats[0]) / stats[1] / R_SCALE
        n2 = (u * u).sum(1, keepdims=True)
        return (np.concatenate([2 * u, n2 - 1], axis=1) / (n2 + 1)).astype(np.float32)

    anq_module.ANQ.train = train
    policies.ANQPolicy.embed = embed

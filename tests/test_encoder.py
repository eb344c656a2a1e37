import numpy as np
import torch as th

from sb3_anq.anq.policies import SimEncoder, contrastive_loss


def trajectory(n_steps=600, seed=0):
    """A smooth random walk in 6-d: consecutive states are close, distant ones are not."""
    rng = np.random.default_rng(seed)
    velocity = rng.normal(size=6)
    states = [rng.normal(size=6)]
    for _ in range(n_steps):
        velocity = 0.9 * velocity + 0.3 * rng.normal(size=6)
        states.append(states[-1] + 0.1 * velocity)
    states = np.array(states, dtype=np.float32)
    return states[:-1], states[1:]


def successor_rate(encoder, obs, next_obs):
    """How often the nearest other state (cosine) of s_t is s_t+1."""
    with th.no_grad():
        z = encoder(th.as_tensor(obs)).numpy()
    sims = z @ z.T
    np.fill_diagonal(sims, -np.inf)
    return float(np.mean(np.argmax(sims, axis=1)[:-1] == np.arange(1, len(obs))))


def test_contrastive_loss_falls_and_successor_becomes_nearest():
    th.manual_seed(0)
    obs, next_obs = trajectory()
    encoder = SimEncoder(6, embedding_dim=16, net_arch=(64, 64, 64))
    optimizer = th.optim.Adam(encoder.parameters(), lr=3e-3)
    rng = np.random.default_rng(1)
    rate_before = successor_rate(encoder, obs, next_obs)
    losses = []
    for _ in range(300):
        batch = rng.integers(0, len(obs), 128)
        loss = contrastive_loss(encoder(th.as_tensor(obs[batch])), encoder(th.as_tensor(next_obs[batch])), 0.1)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.mean(losses[-20:]) < 0.8 * np.mean(losses[:20])
    rate_after = successor_rate(encoder, obs, next_obs)
    chance = 1.0 / (len(obs) - 1)
    assert rate_after > 20 * chance
    assert rate_after >= rate_before


def test_encoder_shape_and_unit_norm():
    encoder = SimEncoder(5, embedding_dim=8)
    layers = [m for m in encoder.net if isinstance(m, th.nn.Linear)]
    assert len(layers) == 4  # the paper's 4-layer MLP
    assert sum(isinstance(m, th.nn.LayerNorm) for m in encoder.net) == 3
    z = encoder(th.randn(7, 5))
    assert z.shape == (7, 8)
    th.testing.assert_close(z.norm(dim=1), th.ones(7))

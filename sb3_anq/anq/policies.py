"""The Sim-Encoder (paper section 3.1) and ANQ's data-driven policy (section 3.4)."""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any, NamedTuple

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import is_vectorized_observation
from torch import nn

from sb3_anq.memory import KeyValueMemory


#: Batches up to this size are embedded with the numpy forward on the CPU, larger ones with torch.
NUMPY_MAX_BATCH = 64


class SimEncoder(nn.Module):
    """
    A 4-layer MLP with LayerNorm that maps an observation to a unit-norm embedding.

    :param obs_dim: flattened observation size
    :param embedding_dim: size of the embedding
    :param net_arch: widths of the three hidden layers (4 linear layers in all)
    :param activation_fn: activation after each hidden LayerNorm
    """

    def __init__(
        self,
        obs_dim: int,
        embedding_dim: int = 64,
        net_arch: list[int] | tuple[int, ...] = (256, 256, 256),
        activation_fn: type[nn.Module] = nn.ReLU,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        last = obs_dim
        for width in net_arch:
            layers += [nn.Linear(last, width), nn.LayerNorm(width), activation_fn()]
            last = width
        layers.append(nn.Linear(last, embedding_dim))
        self.net = nn.Sequential(*layers)
        # Input standardisation (identity unless set_input_statistics is called), kept as buffers
        # so that it is saved with the weights.
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_std", th.ones(obs_dim))
        self._numpy_cache: tuple[tuple[int, ...], list[tuple[Any, ...]]] | None = None
        self._param_list: list[th.Tensor] = []
        self._supports_numpy: bool | None = None

    def forward(self, obs: th.Tensor) -> th.Tensor:
        # eq. (3): e_t = G_theta(s_t), on the unit sphere so that inner product = cosine similarity
        return F.normalize(self.net((obs.flatten(start_dim=1) - self.obs_mean) / self.obs_std), dim=-1)

    def set_input_statistics(self, mean: np.ndarray, std: np.ndarray, min_std: float = 1e-3) -> None:
        """Standardise inputs with this mean and std (std floored at ``min_std``) before the first layer."""
        with th.no_grad():
            self.obs_mean.copy_(th.as_tensor(np.asarray(mean, dtype=np.float32).reshape(-1)))
            self.obs_std.copy_(th.as_tensor(np.maximum(np.asarray(std, dtype=np.float32).reshape(-1), min_std)))

    @property
    def supports_numpy(self) -> bool:
        if self._supports_numpy is None:
            self._supports_numpy = all(
                type(m) in _NUMPY_ACTIVATIONS for m in self.net if not isinstance(m, (nn.Linear, nn.LayerNorm))
            )
        return self._supports_numpy

    def forward_numpy(self, obs: np.ndarray) -> np.ndarray:
        """
        The same function as ``forward`` in float32 numpy, without torch's per-call overhead: one
        env step's query costs tens of microseconds instead of hundreds. Meant for small batches
        (numpy's matrix products are slower than torch's on big ones: ``ANQPolicy.embed`` picks).

        The weights are copied out again whenever a parameter changed (torch bumps a tensor's
        version on in-place updates, which is what optimiser steps and ``load_state_dict`` do), and
        folded so that fewer numpy calls remain: the input standardisation goes into the first
        layer's weights and LayerNorm's mean subtraction into the weights of the layer before it
        (centring the outputs of a linear map is itself linear). Equal to ``forward`` up to float
        rounding.
        """
        if not self._param_list:
            self._param_list = [*self.parameters(), *self.buffers()]
        versions = tuple([p._version for p in self._param_list])
        if self._numpy_cache is None or self._numpy_cache[0] != versions:
            self._numpy_cache = (versions, self._fold_for_numpy())
        hidden, (last_weight, last_bias) = self._numpy_cache[1]
        x = np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)
        if len(x) == 1:  # one env step's query: scalars in Python floats, fewer numpy calls
            for weight, bias, variance_weights, eps, gain, offset, activation in hidden:
                x = np.dot(x, weight)  # LayerNorm's (x - mean(x)) * gain, folded into the weights
                x += bias
                x *= 1.0 / math.sqrt(np.dot(x * x, variance_weights).item() + eps)
                if gain is not None:
                    x *= gain
                x += offset
                activation(x)
            x = np.dot(x, last_weight)
            x += last_bias
            x *= 1.0 / max(math.sqrt(np.dot(x, x.T).item()), 1e-12)
            return x
        for weight, bias, variance_weights, eps, gain, offset, activation in hidden:
            x = np.dot(x, weight)
            x += bias
            scale = np.dot(x * x, variance_weights)
            scale += np.float32(eps)
            np.sqrt(scale, out=scale)
            x /= scale
            if gain is not None:
                x *= gain
            x += offset
            activation(x)
        x = np.dot(x, last_weight)
        x += last_bias
        norm = np.sqrt(np.dot(x * x, self._numpy_ones))
        np.maximum(norm, np.float32(1e-12), out=norm)
        x /= norm
        return x

    def _fold_for_numpy(self) -> tuple[list[tuple[Any, ...]], tuple[np.ndarray, np.ndarray]]:
        modules = list(self.net)
        mean = self.obs_mean.detach().cpu().double().numpy()
        std = self.obs_std.detach().cpu().double().numpy()
        hidden: list[tuple[Any, ...]] = []
        last: tuple[np.ndarray, np.ndarray] | None = None
        first = True
        for i, module in enumerate(modules):
            if not isinstance(module, nn.Linear):
                continue
            weight = module.weight.detach().cpu().double().numpy().T  # (in, out)
            bias = module.bias.detach().cpu().double().numpy()
            if first:  # (x - mean) / std @ W + b = x @ (W / std) + (b - (mean / std) @ W)
                bias = bias - (mean / std) @ weight
                weight = weight / std[:, None]
                first = False
            norm = modules[i + 1] if i + 1 < len(modules) and isinstance(modules[i + 1], nn.LayerNorm) else None
            if norm is None:
                last = (weight.astype(np.float32), bias.astype(np.float32))
                continue
            gain = norm.weight.detach().cpu().double().numpy()
            width = weight.shape[1]
            weight = weight - weight.mean(axis=1, keepdims=True)
            bias = bias - bias.mean()
            # LayerNorm's gain g goes into the weights as well, and the variance is then that of
            # x / g: one matrix product with 1 / (width * g**2). Not where a gain is (nearly) 0.
            fold_gain = bool(np.all(np.abs(gain) >= 1e-3))
            if fold_gain:
                weight, bias, variance_weights = weight * gain, bias * gain, 1.0 / (width * gain**2)
            else:
                variance_weights = np.full(width, 1.0 / width)
            activation = _NUMPY_ACTIVATIONS[type(modules[i + 2])] if i + 2 < len(modules) else _NUMPY_ACTIVATIONS[nn.Identity]
            hidden.append((
                np.ascontiguousarray(weight, dtype=np.float32),
                bias.astype(np.float32),
                variance_weights.astype(np.float32).reshape(width, 1),
                float(norm.eps),
                None if fold_gain else gain.astype(np.float32),
                norm.bias.detach().cpu().numpy().astype(np.float32),
                activation,
            ))
        assert last is not None, "the Sim-Encoder ends with a linear layer"
        self._numpy_ones = np.ones((last[0].shape[1], 1), dtype=np.float32)
        return hidden, last


#: In-place numpy versions of the activations the numpy forward supports.
_NUMPY_ACTIVATIONS = {
    nn.ReLU: lambda x: np.maximum(x, 0.0, out=x),
    nn.Tanh: lambda x: np.tanh(x, out=x),
    nn.Identity: lambda x: x,
}


def contrastive_loss(z_t: th.Tensor, z_next: th.Tensor, temperature: float) -> th.Tensor:
    """
    NT-Xent (SimCLR) loss with the one-step-away state as the positive: for each of the 2N unit
    embeddings the positive is its partner (s_t <-> s_t+1 of the same row), the 2N-2 others of the
    batch are negatives. Minimising it maximises eq. (4), sim(G(s_t), G(s_t+1)).
    """
    n = len(z_t)
    z = th.cat([z_t, z_next], dim=0)
    logits = z @ z.T / temperature
    logits.fill_diagonal_(float("-inf"))
    targets = th.cat([th.arange(n, 2 * n), th.arange(0, n)]).to(z.device)
    return F.cross_entropy(logits, targets)


def check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise a ``ValueError`` that names the space ANQ cannot take, and what to do instead."""
    if not isinstance(action_space, spaces.Box):
        raise ValueError(
            f"ANQ acts in continuous action spaces only: it needs a gymnasium.spaces.Box action space, got "
            f"{action_space}. For Discrete, MultiDiscrete or MultiBinary actions use an algorithm made for them "
            "(e.g. DQN or PPO); combine a Dict or Tuple of continuous actions into one Box with an "
            "action wrapper around the env."
        )
    if not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
        raise ValueError(
            f"ANQ stores actions scaled to [-1, 1] and needs finite action bounds, got {action_space}. "
            "Give the env's action space finite bounds (e.g. gymnasium.wrappers.RescaleAction)."
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"ANQ's Sim-Encoder takes a flat Box observation space, got {observation_space}. "
            "Wrap Dict/Tuple observations with gymnasium.wrappers.FlattenObservation and one-hot encode Discrete ones."
        )
    if is_image_space(observation_space, check_channels=False):
        raise ValueError(
            f"ANQ's Sim-Encoder is an MLP and does not take image observations ({observation_space}). "
            "Use a state-vector observation or a wrapper that turns images into features."
        )


class GaussianActionNoise(NormalActionNoise):
    """
    The exploration noise N(mu, sigma) of eq. (10), drawn from its own numpy ``Generator`` rather
    than numpy's global state, so that ANQ never touches the user's random state. Copies (SB3 makes
    one per env) share the generator: each env draws its own noise from one stream.
    """

    def __init__(self, mean: np.ndarray, sigma: np.ndarray, rng: np.random.Generator):
        super().__init__(mean, sigma)
        self.rng = rng

    def __call__(self) -> np.ndarray:
        return self.rng.normal(self._mu, self._sigma).astype(self._dtype)

    def __deepcopy__(self, memo: dict) -> GaussianActionNoise:
        return GaussianActionNoise(np.copy(self._mu), np.copy(self._sigma), self.rng)


class Choice(NamedTuple):
    """What ``ANQPolicy.choose`` decided, for a batch of ``n`` observations and ``k`` neighbours."""

    actions: np.ndarray  #: (n, action_dim) scaled to [-1, 1]
    chosen: np.ndarray  #: (n,) the key of the row whose action was taken (the largest weight); -1: random
    keys: np.ndarray  #: (n, k) the neighbours' keys, nearest first (-1: none)
    similarities: np.ndarray  #: (n, k) cosine similarity (elite: minus the standardised distance)
    #: (n, k) the action as ``clip(sum_j weights_j * stored_action_j)`` over the neighbours; None
    #: when every action is the chosen row's stored action itself
    weights: np.ndarray | None = None


class EliteEpisodes:
    """
    The best stored episodes, as the policy replays them (not in the paper: issue 17's research,
    docs/research/learning-redesign.md). After each learning phase the ``elite_episodes`` finished
    episodes of highest return are chosen; acting from them means taking the stored action of the
    elite row nearest to the state, by the Euclidean distance of the observations standardised with
    the memory's mean and std at that phase. A closed-loop replay of the best behaviour stored: a
    noisy replay that survives longer becomes elite in turn (hill-climbing in trajectory space).

    :param keys: the elite rows' memory keys
    :param observations: their observations (as the policy sees them), ``(m, obs_dim)``
    :param actions: their stored (scaled) actions
    :param returns: the return of each row's episode
    :param episode_ids: each row's episode
    :param mean: per-dimension mean of the memory's observations at the phase
    :param std: their standard deviation
    """

    def __init__(self, keys: np.ndarray, observations: np.ndarray, actions: np.ndarray, returns: np.ndarray,
                 episode_ids: np.ndarray, mean: np.ndarray, std: np.ndarray):
        self.keys = np.asarray(keys, dtype=np.int64)
        self.observations = np.asarray(observations, dtype=np.float32).reshape(len(self.keys), -1)
        self.actions = np.asarray(actions, dtype=np.float32)
        self.returns = np.asarray(returns, dtype=np.float64)
        self.episode_ids = np.asarray(episode_ids, dtype=np.int64)
        self.mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        self.std = np.maximum(np.asarray(std, dtype=np.float64).reshape(-1), 1e-6)
        self._points = ((self.observations - self.mean) / self.std).astype(np.float32)
        self._sq_norms = np.einsum("ij,ij->i", self._points, self._points)

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def n_episodes(self) -> int:
        """How many episodes the elite rows come from."""
        return len(np.unique(self.episode_ids))

    def standardize(self, observations: np.ndarray) -> np.ndarray:
        """Observations in the elite's coordinates (float64): minus the phase's mean, over its std."""
        return (np.asarray(observations, dtype=np.float64).reshape(len(observations), -1) - self.mean) / self.std

    def nearest(self, observations: np.ndarray, k: int, standardized: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """
        The ``k`` nearest elite rows of each observation: ``(positions in the elite (n, k), distances
        (n, k))``, nearest first. ``standardized``: ``standardize(observations)``, when the caller has it.
        """
        z = (self.standardize(observations) if standardized is None else standardized).astype(np.float32)
        # |z|^2 - 2 z.p + |p|^2, clipped at 0, in place: one (n, m) array instead of four (every env step).
        sq = (2 * z) @ self._points.T
        np.subtract(np.einsum("ij,ij->i", z, z)[:, None], sq, out=sq)
        sq += self._sq_norms
        np.maximum(sq, 0.0, out=sq)
        k = min(int(k), len(self.keys))
        near = np.argpartition(sq, k - 1, axis=1)[:, :k] if k < len(self.keys) else np.tile(np.arange(k), (len(z), 1))
        rows = np.arange(len(z))[:, None]
        near = near[rows, np.argsort(sq[rows, near], axis=1, kind="stable")]
        return near, np.sqrt(sq[rows, near])

    def regression_weights(self, observations: np.ndarray, k: int, ridge: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Locally weighted linear regression of the action on the state over the ``k`` nearest elite
        rows (Atkeson, Moore & Schaal 1997): fit ``a_j = b + K (z_j - z)`` with tricube weights of
        the distance and a ridge penalty on ``K``, and act with ``b``. ``b`` is linear in the stored
        actions, ``b = sum_j w_j a_j``: this returns ``(near (n, k), distances (n, k), w (n, k))``.
        """
        z = self.standardize(observations)
        near, distances = self.nearest(observations, k, standardized=z)
        design = np.empty(near.shape + (z.shape[1] + 1,))  # (n, k, d + 1): 1, z_j - z
        design[:, :, 0] = 1.0
        np.subtract(self._points[near], z[:, None, :], out=design[:, :, 1:])
        scale = np.maximum(distances[:, -1:], 1e-9) * 1.0001
        kernel = (1 - np.minimum(distances / scale, 1.0) ** 3) ** 3  # tricube
        weighted = design * kernel[:, :, None]
        gram = np.einsum("nki,nkj->nij", weighted, design)
        gram += self._ridge_penalty(design.shape[2], ridge)
        rows = np.linalg.solve(gram, np.transpose(weighted, (0, 2, 1)))  # (n, d + 1, k)
        return near, distances, rows[:, 0, :]

    @staticmethod
    @functools.cache
    def _ridge_penalty(size: int, ridge: float) -> np.ndarray:
        """``ridge`` on the gains' diagonal; the intercept is not shrunk: the weights sum to 1."""
        penalty = np.eye(size) * ridge
        penalty[0, 0] = 0.0
        penalty.setflags(write=False)
        return penalty

    def without(self, keys: np.ndarray) -> EliteEpisodes | None:
        """The elite less the rows ``keys`` (``model.forget``); None when nothing is left."""
        kept = ~np.isin(self.keys, keys)
        if not kept.any():
            return None
        return EliteEpisodes(self.keys[kept], self.observations[kept], self.actions[kept], self.returns[kept],
                             self.episode_ids[kept], self.mean, self.std)


class ANQPolicy(BasePolicy):
    """
    ANQ's policy: no actor network. It embeds the observation with the Sim-Encoder, SEARCHes the
    ``n_neighbors`` nearest rows of the memory, and takes the stored action of the neighbour with
    the highest q (eq. 8-10). The policy is therefore its data: ``memory`` is set by the algorithm.

    :param observation_space: observation space (flat Box)
    :param action_space: action space (Box)
    :param lr_schedule: learning-rate schedule of the Sim-Encoder's optimiser
    :param net_arch: hidden widths of the Sim-Encoder (paper: a 4-layer MLP; default [256, 256, 256])
    :param embedding_dim: embedding size (default 64)
    :param activation_fn: activation of the Sim-Encoder
    :param temperature: temperature of the contrastive loss
    :param optimizer_class: optimiser of the Sim-Encoder (paper: Adam)
    :param optimizer_kwargs: extra optimiser arguments
    """

    memory: KeyValueMemory | None
    action_noise: ActionNoise | None

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        embedding_dim: int = 64,
        activation_fn: type[nn.Module] = nn.ReLU,
        temperature: float = 0.1,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        check_spaces(observation_space, action_space)
        if int(embedding_dim) < 1:
            raise ValueError(f"embedding_dim must be at least 1, got {embedding_dim}.")
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}.")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        self.net_arch = list(net_arch) if net_arch is not None else [256, 256, 256]
        self.embedding_dim = int(embedding_dim)
        self.activation_fn = activation_fn
        self.temperature = float(temperature)
        self.obs_dim = int(np.prod(observation_space.shape))
        self.encoder = SimEncoder(self.obs_dim, self.embedding_dim, self.net_arch, activation_fn)
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
        # Set by the algorithm: the memory searched, how many neighbours, the exploration noise,
        # and the elite episodes the policy replays (None: the paper's choice, eq. 9, alone).
        self.memory = None
        self.elite: EliteEpisodes | None = None
        self.elite_neighbors = 1
        self.n_neighbors = 10
        self.action_noise = None
        self._numpy_forward: Any = None  # the encoder's numpy forward while it can run in numpy (else False)
        self._warned_random = False
        self._set_action_bounds()

    def _apply(self, *args: Any, **kwargs: Any) -> ANQPolicy:
        self._numpy_forward = None  # the device may change
        return super()._apply(*args, **kwargs)

    def _set_action_bounds(self) -> None:
        low, high = self.action_space.low, self.action_space.high  # type: ignore[attr-defined]
        self._action_low, self._action_half_range = low, 0.5 * (high - low)

    def unscale_action(self, scaled_action: np.ndarray) -> np.ndarray:
        """SB3's ``unscale_action`` ([-1, 1] to the env's bounds), bit for bit, in fewer numpy calls."""
        # 0.5 * (a + 1) * (high - low) == (a + 1) * (0.5 * (high - low)) exactly: halving is exact
        return self._action_low + (scaled_action + 1.0) * self._action_half_range

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            embedding_dim=self.embedding_dim,
            activation_fn=self.activation_fn,
            temperature=self.temperature,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    # ------------------------------------------------------------------ embedding
    def embed(self, observations: np.ndarray, batch_size: int = 8192) -> np.ndarray:
        """
        Sim-Encoder embeddings ``(n, embedding_dim)`` of a batch of observations, numpy in and out,
        unit norm. Small batches (one env step's queries) go through the numpy forward on the CPU,
        without torch's per-call overhead; large ones (re-embedding the memory) through torch in
        chunks of ``batch_size``, whose matrix products are several times faster, on the encoder's
        device. Both compute the same function, equal up to float rounding.
        """
        obs = np.asarray(observations, dtype=np.float32).reshape(-1, self.obs_dim)
        if self._numpy_forward is None:  # reset by _apply (.to(device), .cpu(), .cuda())
            encoder = self.encoder
            self._numpy_forward = encoder.forward_numpy if encoder.obs_mean.device.type == "cpu" and encoder.supports_numpy else False
        if len(obs) <= NUMPY_MAX_BATCH and self._numpy_forward:
            return self._numpy_forward(obs)  # the per-step path: no torch call at all
        out = np.empty((len(obs), self.embedding_dim), dtype=np.float32)
        device = self.encoder.obs_mean.device
        with th.no_grad():
            for start in range(0, len(obs), batch_size):
                chunk = th.from_numpy(obs[start : start + batch_size]).to(device)
                out[start : start + batch_size] = self.encoder(chunk).cpu().numpy()
        return out

    # ------------------------------------------------------------------ acting
    def neighbors(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SEARCH the memory for the ``n_neighbors`` nearest rows of each observation: ``(keys, similarities)``."""
        if self.memory is None:
            raise RuntimeError("the policy has no memory attached: use it through the ANQ algorithm.")
        return self.memory.search(self.embed(observations), self.n_neighbors, normalized=True)

    def choose(self, observations: np.ndarray, from_elite: np.ndarray | None = None) -> Choice:
        """
        The action choice. The paper's, eq. (8)-(9): among the neighbours, the row with the highest
        q (the first on ties); before any index exists (nothing learnt yet) the action is uniform
        random. With an elite (``elite_episodes``), an action from the best stored episodes instead
        (``_choose_from_elite``): for every observation, or for those marked in ``from_elite`` (the
        exploring policy draws per episode which one it follows).
        """
        if self.elite is None or (from_elite is not None and not from_elite.any()):
            return self._choose_by_q(observations)
        if from_elite is None or from_elite.all():
            return self._choose_from_elite(observations)
        by_q, elite = self._choose_by_q(observations), self._choose_from_elite(observations[from_elite])
        width = max(by_q.keys.shape[1], elite.keys.shape[1])
        merged = []
        for name, fill in (("actions", None), ("chosen", None), ("keys", -1), ("similarities", -np.inf), ("weights", 0.0)):
            mine, theirs = getattr(by_q, name), getattr(elite, name)
            if name == "weights":
                mine, theirs = _one_hot_weights(by_q) if mine is None else mine, _one_hot_weights(elite) if theirs is None else theirs
            if fill is not None:
                mine, theirs = _pad_columns(mine, width, fill), _pad_columns(theirs, width, fill)
            mine = mine.copy()
            mine[from_elite] = theirs
            merged.append(mine)
        return Choice(*merged)

    def _choose_from_elite(self, observations: np.ndarray) -> Choice:
        """
        The nearest elite row's stored action (``elite_neighbors=1``), or a locally weighted linear
        regression of the action over the ``elite_neighbors`` nearest elite rows, ``clip(sum_j w_j
        a_j)`` (``EliteEpisodes.regression_weights``; the chosen row is the one of largest weight).
        """
        assert self.elite is not None
        weights = None
        if self.elite_neighbors > 1:
            near, distances, weights = self.elite.regression_weights(observations, self.elite_neighbors)
            actions = _clip_to_unit(np.einsum("nk,nka->na", weights, self.elite.actions[near])).astype(np.float32)
            chosen = self.elite.keys[near[np.arange(len(near)), weights.argmax(axis=1)]]
            weights = weights.astype(np.float32)
        else:
            near, distances = self.elite.nearest(observations, self.n_neighbors)
            actions, chosen = self.elite.actions[near[:, 0]], self.elite.keys[near[:, 0]]
        return Choice(actions, chosen, self.elite.keys[near], (-distances).astype(np.float32), weights)

    def _choose_by_q(self, observations: np.ndarray) -> Choice:
        assert self.memory is not None
        memory = self.memory
        keys, sims = self.neighbors(observations)
        n = len(keys)
        if n == 1 and min(keys[0].tolist()) >= 0:  # one env step, every neighbour found: kept lean
            chosen = keys[:, memory.q_of(keys[0]).argmax()]
            return Choice(memory.action_of(chosen), chosen, keys, sims)
        if (keys >= 0).all():
            chosen = keys[np.arange(n), np.argmax(memory.q_of(keys), axis=1)]
            return Choice(memory.action_of(chosen), chosen, keys, sims)
        found = keys >= 0
        rows_with = found.any(axis=1)
        q = np.where(found, memory.q_of(np.where(found, keys, 0)), -np.inf)  # a missing neighbour never wins
        picked = keys[np.arange(n), np.argmax(q, axis=1)]
        chosen = np.where(rows_with, picked, -1)
        actions = np.empty((n, self.action_space.shape[0]), dtype=np.float32)  # type: ignore[index]
        actions[rows_with] = memory.action_of(picked[rows_with])
        if not rows_with.all():  # no neighbour at all (nothing indexed yet)
            if not memory.is_indexed and not self._warned_random:
                warnings.warn(
                    "ANQ acts uniformly at random (also with deterministic=True): no learning phase has run yet, "
                    "so the memory has no index to act from. The first phase comes after train_freq env steps "
                    "of learn(); train longer or lower train_freq.",
                    stacklevel=3,
                )
                self._warned_random = True
            actions[~rows_with] = self.random_actions(int((~rows_with).sum()))
        return Choice(actions, chosen, keys, sims)

    def forget(self, keys: Any) -> np.ndarray:
        """FORGET rows (``ANQ.forget``): dropped from the memory (index rebuilt) and from the elite."""
        assert self.memory is not None
        dropped = self.memory.forget(keys)
        if self.elite is not None:
            self.elite = self.elite.without(dropped)
        return dropped

    def random_actions(self, n: int) -> np.ndarray:
        """``n`` uniformly random actions, scaled to [-1, 1] (from the action space's own RNG)."""
        return self.scale_action(np.array([self.action_space.sample() for _ in range(n)]))

    def scaled_action(
        self, observations: np.ndarray, action_noise: ActionNoise | None = None, from_elite: np.ndarray | None = None
    ) -> np.ndarray:
        """
        Action in [-1, 1]: the chosen neighbour's, plus one draw of ``action_noise`` (eq. 10; the
        exploring policy), clipped to the bounds. Without noise, exactly a stored action.
        """
        actions = self.choose(observations, from_elite).actions
        if action_noise is None:
            return actions
        noise = action_noise()
        if not (np.ndim(noise) == 2 and len(noise) == len(actions)) and not (np.ndim(noise) == 1 and len(actions) == 1):
            # a batch that is not one row per env: one draw (of the first env's noise) per row
            noise = np.stack([np.reshape(action_noise(), (-1, actions.shape[1]))[0] for _ in range(len(actions))])
        return _clip_to_unit(actions + noise)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict``: the action in the env's bounds. ``deterministic=True`` returns exactly the
        stored action of the best neighbour; otherwise (the exploring policy) the exploration noise
        is added once and the result clipped to the bounds.
        """
        obs, vectorized = self.check_observation(observation)
        actions = self.unscale_action(self.scaled_action(obs, None if deterministic else self.action_noise))
        actions = actions.reshape((-1, *self.action_space.shape))  # type: ignore[misc]
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, state

    def check_observation(self, observation: Any) -> tuple[np.ndarray, bool]:
        """Validate shape and values of an observation for ``predict``: ``(batch, vectorized)``."""
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "predict() got a tuple (obs, info): you are mixing the Gymnasium API `obs, info = env.reset()` "
                "with the VecEnv API `obs = vec_env.reset()`. Pass the observation only."
            )
        if isinstance(observation, dict):
            raise ValueError("ANQ takes a flat Box observation, got a dict.")
        obs = np.asarray(observation)
        if obs.dtype == object or not (np.issubdtype(obs.dtype, np.number) or obs.dtype == bool):
            raise ValueError(f"observation must be numeric, got dtype {obs.dtype}.")
        try:
            vectorized = is_vectorized_observation(obs, self.observation_space)
        except ValueError as error:
            raise ValueError(
                f"observation of shape {obs.shape} does not fit the observation space {self.observation_space} "
                f"(expected {self.observation_space.shape} or (n_envs, *{self.observation_space.shape})): {error}"
            ) from None
        obs = obs.reshape((-1, *self.observation_space.shape)).astype(np.float32)  # type: ignore[misc]
        if not np.isfinite(obs).all():
            raise ValueError(
                "observation contains NaN or inf: ANQ cannot embed it. Check the env's output (or the "
                "VecNormalize statistics) before calling predict/explain."
            )
        return obs, vectorized

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:
        actions = self.scaled_action(observation.cpu().numpy(), None if deterministic else self.action_noise)
        return th.as_tensor(actions, device=self.device)


def _clip_to_unit(actions: np.ndarray) -> np.ndarray:
    """``np.clip(actions, -1, 1)`` in place, in fewer microseconds (every env step); returns ``actions``."""
    np.minimum(actions, 1.0, out=actions)
    np.maximum(actions, -1.0, out=actions)
    return actions


def _one_hot_weights(choice: Choice) -> np.ndarray:
    return ((choice.keys == choice.chosen[:, None]) & (choice.chosen[:, None] >= 0)).astype(np.float32)


def _pad_columns(values: np.ndarray, width: int, fill: float) -> np.ndarray:
    if values.shape[1] >= width:
        return values
    return np.concatenate([values, np.full((len(values), width - values.shape[1]), fill, dtype=values.dtype)], axis=1)


MlpPolicy = ANQPolicy

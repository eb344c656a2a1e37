"""The Sim-Encoder (paper section 3.1) and ANQ's data-driven policy (section 3.4)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import is_vectorized_observation
from torch import nn

from sb3_anq.anq.acting import ActingRule, Decision, rule_class, uniform_actions
from sb3_anq.anq.checks import check_spaces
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


class ANQPolicy(BasePolicy):
    """
    ANQ's policy: no actor network. It embeds the observation with the Sim-Encoder and acts from
    the memory's rows through its acting rule (:mod:`sb3_anq.anq.acting`): by default the paper's,
    the stored action of the neighbour with the highest q (eq. 8-10). The policy is therefore its
    data: the algorithm passes it the memory (:meth:`attach`).

    :param observation_space: observation space (flat Box)
    :param action_space: action space (Box)
    :param lr_schedule: learning-rate schedule of the Sim-Encoder's optimiser
    :param net_arch: hidden widths of the Sim-Encoder (paper: a 4-layer MLP; default [256, 256, 256])
    :param embedding_dim: embedding size (default 64)
    :param activation_fn: activation of the Sim-Encoder
    :param temperature: temperature of the contrastive loss
    :param optimizer_class: optimiser of the Sim-Encoder (paper: Adam)
    :param optimizer_kwargs: extra optimiser arguments
    :param n_neighbors: rows retrieved per choice (ANQ passes its ``n_neighbors`` argument)
    :param acting_rule: ``"best_q"`` (the paper's, eq. 8-9), ``"elite"`` (the best stored episodes,
        not in the paper) or an :class:`~sb3_anq.anq.acting.ActingRule` subclass
    :param acting_rule_kwargs: the rule's own settings, e.g. ``dict(elite_episodes=10, elite_neighbors=16)``
    """

    memory: KeyValueMemory | None
    acting_rule: ActingRule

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
        n_neighbors: int = 10,
        acting_rule: str | type[ActingRule] = "best_q",
        acting_rule_kwargs: dict[str, Any] | None = None,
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
        self.acting_rule_kwargs = dict(acting_rule_kwargs or {})
        self.acting_rule = rule_class(acting_rule)(action_space, self.embed, n_neighbors, **self.acting_rule_kwargs)  # type: ignore[arg-type]
        self._acting_rule_spec = acting_rule
        self.memory = None  # given by the algorithm: attach()
        self._numpy_forward: Any = None  # the encoder's numpy forward while it can run in numpy (else False)
        self._set_action_bounds()

    def attach(self, memory: KeyValueMemory, rng: np.random.Generator | None = None) -> None:
        """Act from ``memory`` (the algorithm's), and draw the acting rule's own random choices from ``rng``."""
        self.memory = memory
        self.acting_rule.attach(memory, rng)

    @property
    def n_neighbors(self) -> int:
        """Rows retrieved per choice: the acting rule's (ANQ's value estimate takes as many)."""
        return self.acting_rule.n_neighbors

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
            n_neighbors=self.n_neighbors,
            acting_rule=self._acting_rule_spec,
            acting_rule_kwargs=self.acting_rule_kwargs,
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
    def choose(self, observations: np.ndarray) -> Decision:
        """The deterministic policy's decision for a batch of observations, with its evidence (the acting rule's ``act``)."""
        return self.acting_rule.act(observations)

    def forget(self, keys: Any) -> np.ndarray:
        """FORGET rows (``ANQ.forget``): dropped from the memory (left out of every search until the next INDEX rebuilds without them) and from the acting rule."""
        assert self.memory is not None
        dropped = self.memory.forget(keys)
        self.acting_rule.forget(dropped)
        return dropped

    def random_actions(self, n: int) -> np.ndarray:
        """``n`` uniformly random actions, scaled to [-1, 1] (from the action space's own RNG)."""
        return uniform_actions(self.action_space, n)  # type: ignore[arg-type]

    def scaled_action(self, observations: np.ndarray, action_noise: ActionNoise | None = None, exploring: bool = False) -> np.ndarray:
        """
        Action in [-1, 1]: the acting rule's, plus one draw of ``action_noise`` (eq. 10; the
        exploring policy), clipped to the bounds. ``exploring``: one row per env of ``learn()``'s
        rollout (the rule's ``explore``). Without noise and not exploring, the deterministic policy.
        """
        actions = self.acting_rule.explore(observations) if exploring else self.acting_rule.act(observations).actions
        if action_noise is None:
            return actions
        noise = action_noise()
        if not (np.ndim(noise) == 2 and len(noise) == len(actions)) and not (np.ndim(noise) == 1 and len(actions) == 1):
            # a batch that is not one row per env: one draw (of the first env's noise) per row
            noise = np.stack([np.reshape(action_noise(), (-1, actions.shape[1]))[0] for _ in range(len(actions))])
        quiet = self.acting_rule.without_noise() if exploring else None
        if quiet is not None and quiet.any():  # the rule runs these envs' episodes without noise
            noise = np.where(quiet[:, None], 0.0, np.reshape(noise, actions.shape))
        return _clip_to_unit(actions + noise)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        action_noise: ActionNoise | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict``: the action in the env's bounds. ``deterministic=True`` returns the acting
        rule's action (the paper's: exactly the stored action of the best neighbour); otherwise one draw
        of ``action_noise`` (the algorithm's exploration noise, which ``ANQ.predict`` passes) is added and
        the result clipped to the bounds.
        """
        obs, vectorized = self.check_observation(observation)
        actions = self.unscale_action(self.scaled_action(obs, None if deterministic else action_noise))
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
        # The exploration noise is the algorithm's (ANQ.predict): the policy alone acts deterministically.
        return th.as_tensor(self.scaled_action(observation.cpu().numpy()), device=self.device)


def _clip_to_unit(actions: np.ndarray) -> np.ndarray:
    """``np.clip(actions, -1, 1)`` in place, in fewer microseconds (every env step); returns ``actions``."""
    np.minimum(actions, 1.0, out=actions)
    np.maximum(actions, -1.0, out=actions)
    return actions


MlpPolicy = ANQPolicy

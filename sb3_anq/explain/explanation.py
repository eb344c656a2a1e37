"""Answers to "why this action?" (paper section 4.2, Figure 4): the retrieved memory rows behind a choice.

An explanation is built from the very call that acts (the acting rule's decision,
``ANQPolicy.choose``), so its action is the deterministic policy's action by construction, not a
reconstruction of it, and it says how the rule formed the action from the rows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_anq.anq.acting.base import RuleDescription

if TYPE_CHECKING:
    from sb3_anq.anq.policies import ANQPolicy

#: What an explanation says when there was no evidence to act on.
NO_INDEX_REASON = (
    "my memory has no index yet (no learning phase has run), so I acted uniformly at random; "
    "there is no evidence, and predict(deterministic=True) is random too"
)
NO_NEIGHBOUR_REASON = "no live memory row was found near this state, so I acted uniformly at random"


@dataclass(slots=True)
class Evidence:
    """One retrieved memory row: a past state, what was done there and what it led to."""

    rank: int  #: 0 = the most similar
    key: int  #: memory key (``memory.get(key)`` returns this row while it is kept)
    #: the rule's nearness of the row, larger is nearer (``Decision.similarities``): the cosine similarity
    #: of the embeddings under the paper's rule, minus the standardised observation distance under the elite's
    similarity: float
    observation: np.ndarray  #: stored s_t (unnormalised)
    next_observation: np.ndarray  #: stored s_t+1
    action: np.ndarray  #: the action taken there, in the env's bounds
    scaled_action: np.ndarray  #: the same, as stored (scaled to [-1, 1])
    reward: float  #: r_t
    q: float  #: q(s_t, a_t) after the last learning phase
    terminated: bool
    truncated: bool
    episode_id: int
    episode_step: int  #: step within its episode (0 = first)
    env_index: int
    timestep: int  #: global env step at which it was collected
    sim_state: np.ndarray | None = None  #: MuJoCo concat(qpos, qvel) of s_t, if kept
    #: its weight in the action, which is ``clip(sum of weight * scaled_action, -1, 1)`` over the
    #: evidence where the rule combines rows (``Decision.weights``); None where the action is the chosen row's own
    weight: float | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in self.__slots__:
            value = getattr(self, name)
            out[name] = value.tolist() if isinstance(value, np.ndarray) else value
        return out


@dataclass(frozen=True)
class Explanation:
    """
    The answer to "why did you take this action in this state?", read from the acting rule's
    :class:`~sb3_anq.anq.acting.Decision` alone (the rule's ``describe`` gives the words).

    ``action`` is exactly ``predict(observation, deterministic=True)``; ``evidence`` holds the rows
    the rule used, nearest first; ``combination`` says how they formed the action. Where the rule
    takes one row's action (``combines`` false: the paper's rule "q", eq. 9, or the nearest elite row)
    the action is the stored action of ``chosen``. Where it combines them, the action is
    ``unscale(clip(weighted_sum, -1, 1))`` with ``weighted_sum = sum of e.weight * e.scaled_action``
    (``chosen``: the row of largest weight), or ``unscale(clip(weighted_sum + correction, -1, 1))``
    where the rule adds a correction (``elite_ars``: ``M z - sum_j w_j c_j``, ``M`` the rule's ``correction``
    matrix, ``z`` the state standardised by the elite's statistics, ``c_j`` the correction row j's
    action was taken with). Units: ``action`` and each row's
    ``action`` are in the env's bounds; ``scaled_action``, ``weighted_sum``, ``correction`` and each
    row's ``scaled_action`` in scaled units (the bounds mapped to [-1, 1]), where the rule computes;
    the text, the report and the viewer say so beside each number. When ``random`` is true there was
    nothing to retrieve (see ``reason``): the action was uniform random, ``chosen`` is None and
    ``evidence`` empty.
    """

    observation: np.ndarray  #: as given to ``explain`` (what ``predict`` takes)
    action: np.ndarray  #: in the env's bounds
    evidence: tuple[Evidence, ...]
    chosen_rank: int | None
    random: bool = False
    reason: str = ""
    rule: str = "q"  #: the name of the rule that decided (``Decision.rule``)
    n_neighbors: int = 0  #: how many rows the rule retrieved (the evidence: fewer where some were missing)
    scaled_action: np.ndarray | None = None  #: the action in scaled units ([-1, 1]), as the rule formed it
    weighted_sum: np.ndarray | None = None  #: where the rule combines rows: the weighted sum before the clip (scaled units)
    correction: np.ndarray | None = None  #: a term the rule added to the weighted sum before the clip (scaled units)
    #: values the rule gives the evidence rows (``RuleDescription.row_values``), one per row, by name
    row_values: dict[str, tuple[float, ...]] = field(default_factory=dict)
    description: RuleDescription = RuleDescription()  #: the rule's words for this decision

    @property
    def chosen(self) -> Evidence | None:
        """The evidence row the action came from (None when it was random)."""
        return None if self.chosen_rank is None else self.evidence[self.chosen_rank]

    @property
    def combines(self) -> bool:
        """The action is a weighted combination of the rows' stored actions, not one row's own."""
        return self.weighted_sum is not None and not self.random

    @property
    def elite_returns(self) -> tuple[float, ...]:
        """Under the elite rules: each evidence row's episode return (empty elsewhere)."""
        return self.row_values.get("episode return", ())

    @property
    def weights(self) -> np.ndarray:
        """Each evidence row's weight in the scaled action (1 on ``chosen``, 0 elsewhere where the action is its own)."""
        if self.combines:
            return np.array([e.weight for e in self.evidence], dtype=np.float64)
        return np.array([1.0 if e.rank == self.chosen_rank else 0.0 for e in self.evidence])

    def nearness(self, row: Evidence) -> float:
        """The nearness of ``row`` as the rule names it (``description.nearness``: the similarity, or a distance)."""
        return self.description.nearness_sign * row.similarity

    @property
    def combination(self) -> str:
        """How the action was formed from the evidence, as a formula."""
        if self.random:
            return "uniform random (no evidence)"
        if self.combines:
            plus = "" if self.correction is None else f" + {self.description.correction}"
            return f"action = unscale(clip(sum_j weight_j * scaled_action_j{plus}, -1, 1))"
        return f"action = the stored action of the chosen row ({self.description.chosen})"

    def __str__(self) -> str:
        act = _vector(self.action)
        if self.random or self.chosen is None:
            return f"Why {act}?\nI have no evidence for it: {self.reason}."
        words, best, n = self.description, self.chosen, len(self.evidence)
        near = [self.nearness(e) for e in self.evidence]
        span = f"{words.nearness} {near[0]:.3f}" + (f" to {near[-1]:.3f}" if n > 1 else "")
        lines = [f"Why {act}?"]
        if self.combines:
            lines.append(
                f"My action combines the actions I took in the {n} {words.evidence} ({span}): {words.weights}, i.e. the sum "
                f"of weight * stored action over the rows below (the weights sum to {self.weights.sum():.3f}), clipped to "
                f"the action bounds. The largest weight, {best.weight:.3f}, is on {self._where(best)}.")
            lines.append(self._arithmetic())
        else:
            lines.append(
                f"I chose this action because in {n} {words.evidence} ({span}) this is what I did in {words.chosen}: "
                f"{self._where(best)}, where it earned a reward of {best.reward:.3f} and is worth q = {best.q:.3f}.")
        columns = list(self.row_values)
        lines.append(f"The {n} {words.evidence}, nearest first (action: in the env's bounds"
                     + ("; scaled action: in [-1, 1], as the rule sums it" if self.combines else "") + "):")
        lines.append(f"  {'':1}{'rank':>4} {'key':>8} {words.nearness:>10} {'weight':>7} {'q':>10} {'reward':>9} {'episode:step':>13}"
                     + "".join(f" {name:>14}" for name in columns) + "  action" + ("  scaled action" if self.combines else ""))
        for e, weight, nearness in zip(self.evidence, self.weights.tolist(), near):
            mark = "*" if e.rank == best.rank else " "
            lines.append(
                f"  {mark}{e.rank + 1:>4} {e.key:>8} {nearness:>10.4f} {weight:>7.4f} {e.q:>10.3f} {e.reward:>9.3f} "
                f"{f'{e.episode_id}:{e.episode_step}':>13}" + "".join(f" {self.row_values[name][e.rank]:>14.3f}" for name in columns)
                + f"  {_vector(e.action)}" + (f"  {_vector(e.scaled_action, 4)}" if self.combines else ""))
        if self.combines:
            lines.append("(* = the row of largest weight.)")
        else:
            lines.append(f"(* = the row whose action I repeat: {words.chosen}; its weight is 1, every other row's 0.)")
        if words.nearness_note:
            lines.append(f"({words.nearness_note}.)")
        return "\n".join(lines)

    def _where(self, row: Evidence) -> str:
        values = "".join(f", {name} {self.row_values[name][row.rank]:.3f}" for name in self.row_values)
        return (f"memory row {row.key} (episode {row.episode_id}, step {row.episode_step}, collected at timestep "
                f"{row.timestep}, {self.description.nearness} {self.nearness(row):.3f}{values})")

    def _arithmetic(self) -> str:
        """The combination's sum, correction and clip, in scaled units, then the action in the env's bounds."""
        assert self.weighted_sum is not None and self.scaled_action is not None
        words = self.description
        line = ("In scaled units (the action bounds mapped to [-1, 1], where the rule computes): the sum of weight * "
                f"scaled stored action is {_vector(self.weighted_sum, 4)}")
        if self.correction is not None:
            line += (f"; plus {words.correction_note}, {words.correction} = {_vector(self.correction, 4)}; together "
                     f"{_vector(self.weighted_sum + self.correction, 4)}")
        return line + (f"; clipped to [-1, 1]: {_vector(self.scaled_action, 4)}; in the env's bounds: "
                       f"{_vector(self.action)}.")

    def to_dict(self) -> dict[str, Any]:
        """Plain lists, numbers and strings (JSON-ready)."""
        words = self.description
        return {
            "rule": self.rule,
            "combination": self.combination,
            "description": {name: getattr(words, name) for name in _WORDS},
            "n_neighbors": self.n_neighbors,
            "row_values": {name: list(values) for name, values in self.row_values.items()},
            "elite_returns": list(self.elite_returns),
            "weights": self.weights.tolist(),
            "scaled_action": None if self.scaled_action is None else self.scaled_action.tolist(),
            "weighted_sum": None if self.weighted_sum is None else self.weighted_sum.tolist(),
            "correction": None if self.correction is None else self.correction.tolist(),
            "action": self.action.tolist(),
            "random": self.random,
            "reason": self.reason,
            "chosen_rank": self.chosen_rank,
            "chosen": None if self.chosen is None else self.chosen.to_dict(),
            "evidence": [e.to_dict() for e in self.evidence],
            "observation": self.observation.tolist(),
            "text": str(self),
        }

    def to_json(self, **kwargs: Any) -> str:
        return json.dumps(self.to_dict(), **kwargs)


#: The words of a description that ``to_dict`` gives (its facts and row values are the report's and the rows').
_WORDS = ("policy", "evidence", "chosen", "weights", "nearness", "nearness_sign", "nearness_note", "correction",
          "correction_note")


def _vector(values: np.ndarray, digits: int = 3) -> str:
    return "[" + ", ".join(f"{v:.{digits}f}" for v in np.asarray(values).reshape(-1)) + "]"


def explain(policy: ANQPolicy, observation: Any) -> Explanation | list[Explanation]:
    """
    Explanations of the deterministic choices of ``policy`` for ``observation`` (one observation,
    or a batch ``(n, *obs_shape)`` giving a list). The same validation, the same decision of the
    acting rule (``policy.choose``) and the same unscaling as ``predict(observation, deterministic=True)``.
    """
    memory = policy.memory
    if memory is None:
        raise RuntimeError("the policy has no memory attached: use it through the ANQ algorithm.")
    obs, vectorized = policy.check_observation(observation)
    decision = policy.choose(obs)
    chosen, keys = decision.chosen, decision.keys
    actions = policy.unscale_action(decision.actions).reshape((-1, *policy.action_space.shape))  # type: ignore[misc]

    if decision.weights is not None and decision.weighted_sum is None:
        raise ValueError(f"the acting rule {decision.rule!r} gave weights without their sum: a Decision with weights "
                         "carries weighted_sum, the sum before the clip.")
    words = policy.acting_rule.describe(decision)

    found = keys >= 0
    rows = memory.get(keys[found])  # one GET for the whole batch, rows in (observation, rank) order
    all_evidence = _evidence_rows(rows, decision.similarities[found], policy)
    if decision.weights is not None:
        for row, weight in zip(all_evidence, decision.weights[found].tolist()):
            row.weight = weight
    reason = NO_INDEX_REASON if not memory.is_indexed else NO_NEIGHBOUR_REASON
    n_found = found.sum(axis=1).tolist()
    chosen_list = chosen.tolist()
    explanations = []
    offset = 0
    for i in range(len(obs)):
        if chosen_list[i] < 0:
            explanations.append(Explanation(obs[i], actions[i], (), None, random=True, reason=reason))
        else:
            evidence = all_evidence[offset : offset + n_found[i]]
            chosen_rank = 0
            for rank, row in enumerate(evidence):
                row.rank = rank
                if row.key == chosen_list[i]:
                    chosen_rank = rank
            explanations.append(Explanation(
                obs[i], actions[i], tuple(evidence), chosen_rank, rule=decision.rule,
                n_neighbors=keys.shape[1], scaled_action=decision.actions[i],
                weighted_sum=None if decision.weighted_sum is None else decision.weighted_sum[i],
                correction=None if decision.correction is None else decision.correction[i],
                row_values={name: tuple(float(values.get(e.key, np.nan)) for e in evidence)
                            for name, values in words.row_values.items()},
                description=words))
        offset += n_found[i]
    return explanations if vectorized else explanations[0]


def _evidence_rows(rows: dict[str, np.ndarray], similarities: np.ndarray, policy: ANQPolicy) -> list[Evidence]:
    """One :class:`Evidence` per row of a GET result, the columns converted once for all rows."""
    n = len(rows["key"])
    actions = policy.unscale_action(rows["action"])
    if "sim_state" in rows:
        states = rows["sim_state"]
        has_state = np.isfinite(states).all(axis=1).tolist()
    else:
        states, has_state = None, [False] * n
    columns = zip(
        rows["key"].tolist(), similarities.tolist(), rows["reward"].tolist(), rows["q"].tolist(),
        rows["terminated"].tolist(), rows["truncated"].tolist(), rows["episode_id"].tolist(),
        rows["episode_step"].tolist(), rows["env_index"].tolist(), rows["timestep"].tolist(), has_state,
    )
    observations, next_observations, scaled = rows["observation"], rows["next_observation"], rows["action"]
    return [
        Evidence(0, key, sim, observations[i], next_observations[i], actions[i], scaled[i], reward, q, term, trunc,
                 episode, step, env, timestep, states[i] if state_ok else None)  # type: ignore[index]
        for i, (key, sim, reward, q, term, trunc, episode, step, env, timestep, state_ok) in enumerate(columns)
    ]

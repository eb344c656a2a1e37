"""Answers to "why this action?" (paper section 4.2, Figure 4): the retrieved memory rows behind a choice.

An explanation is built from the very call that acts (the acting rule's decision,
``ANQPolicy.choose``), so its action is the deterministic policy's action by construction, not a
reconstruction of it, and it says how the rule formed the action from the rows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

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
    #: cosine similarity of its embedding to the query's; under the elite rules minus the Euclidean
    #: distance of the standardised observations (so that larger is nearer under every rule)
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
    #: evidence (rule "elite regression"); None where the action is the chosen row's own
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
    The answer to "why did you take this action in this state?".

    ``action`` is exactly ``predict(observation, deterministic=True)``; ``evidence`` holds the rows
    the rule used, most similar first; ``combination`` says how they formed the action. Under the
    rules "q" (the neighbour with the highest q, eq. 9) and "elite" (the nearest row of the best
    episodes) the action is the stored action of ``chosen``; under "elite regression" it is
    ``clip(weighted_sum, -1, 1)`` in scaled units, ``weighted_sum = sum of e.weight * e.scaled_action``,
    unscaled to the env's bounds (``chosen``: the row of largest weight); under the rule ``elite_ars`` the
    sum clipped is ``weighted_sum + correction``, ``correction = M z`` (``M``: the rule's ``correction``
    matrix, ``z``: the state standardised by the elite's statistics). When ``random`` is true there
    was nothing to retrieve (see ``reason``): the action was uniform random, ``chosen`` is None and
    ``evidence`` empty.
    """

    observation: np.ndarray  #: as given to ``explain`` (what ``predict`` takes)
    action: np.ndarray  #: in the env's bounds
    evidence: tuple[Evidence, ...]
    chosen_rank: int | None
    random: bool = False
    reason: str = ""
    #: how the action was chosen: "q" (the highest q among the neighbours, eq. 9), "elite" (the
    #: nearest state of the best stored episodes) or "elite regression" (a weighted combination of
    #: the actions of the nearest states of the best episodes)
    rule: str = "q"
    elite_returns: tuple[float, ...] = ()  #: under the elite rules: each evidence row's episode return
    n_neighbors: int = 0  #: how many rows the rule retrieved (the evidence: fewer where some were missing)
    scaled_action: np.ndarray | None = None  #: the action in scaled units ([-1, 1]), as the rule formed it
    weighted_sum: np.ndarray | None = None  #: "elite regression": the weighted sum before the clip (scaled units)
    correction: np.ndarray | None = None  #: ``elite_ars``: ``M z``, added to the weighted sum before the clip (scaled units)

    @property
    def chosen(self) -> Evidence | None:
        """The evidence row the action came from (None when it was random)."""
        return None if self.chosen_rank is None else self.evidence[self.chosen_rank]

    @property
    def weights(self) -> np.ndarray:
        """Each evidence row's weight in the scaled action (1 on ``chosen``, 0 elsewhere where the action is its own)."""
        if self.weighted_sum is not None:
            return np.array([e.weight for e in self.evidence], dtype=np.float64)
        return np.array([1.0 if e.rank == self.chosen_rank else 0.0 for e in self.evidence])

    @property
    def combination(self) -> str:
        """How the action was formed from the evidence, as a formula."""
        if self.random:
            return "uniform random (no evidence)"
        if self.correction is not None:
            return "action = unscale(clip(sum_j weight_j * scaled_action_j + M z, -1, 1))"
        if self.weighted_sum is not None:
            return "action = unscale(clip(sum_j weight_j * scaled_action_j, -1, 1))"
        which = "the highest q among the neighbours" if self.rule == "q" else "the nearest row of the best episodes"
        return f"action = the stored action of the chosen row ({which})"

    def __str__(self) -> str:
        act = _vector(self.action)
        if self.random or self.chosen is None:
            return f"Why {act}?\nI have no evidence for it: {self.reason}."
        best = self.chosen
        if self.rule.startswith("elite"):
            return self._elite_text()
        if self.weighted_sum is not None:
            return self._weighted_text()
        n = len(self.evidence)
        sims = [e.similarity for e in self.evidence]
        others = [e.q for e in self.evidence if e.rank != best.rank]
        lines = [
            f"Why {act}?",
            f"I chose this action because in {n} similar past state{'s' if n > 1 else ''} "
            f"(cosine similarity {max(sims):.3f}" + (f" down to {min(sims):.3f})" if n > 1 else ")")
            + f" this is what I did in the one that turned out best: memory row {best.key} "
            f"(episode {best.episode_id}, step {best.episode_step}, collected at timestep {best.timestep}, "
            f"similarity {best.similarity:.3f}), where it earned a reward of {best.reward:.3f} "
            f"and is worth q = {best.q:.3f}.",
        ]
        if others:
            lines.append(
                f"The other {len(others)} similar state{'s' if len(others) > 1 else ''} are worth "
                f"q = {min(others):.3f} to {max(others):.3f} with the actions taken there:"
            )
        else:
            lines.append("It was the only similar state I found:")
        lines.append(f"  {'':1}{'rank':>4} {'key':>8} {'similarity':>10} {'q':>10} {'reward':>9} {'episode:step':>13}  action")
        for e in self.evidence:
            mark = "*" if e.rank == best.rank else " "
            lines.append(
                f"  {mark}{e.rank + 1:>4} {e.key:>8} {e.similarity:>10.4f} {e.q:>10.3f} {e.reward:>9.3f} "
                f"{f'{e.episode_id}:{e.episode_step}':>13}  {_vector(e.action)}"
            )
        lines.append("(* = the row whose action I repeat: the highest q among the neighbours.)")
        return "\n".join(lines)

    def _elite_text(self) -> str:
        best = self.chosen
        assert best is not None
        where = (f"memory row {best.key} (episode {best.episode_id}, step {best.episode_step}, an episode that "
                 f"returned {self.elite_returns[best.rank]:.1f}; collected at timestep {best.timestep}; standardised "
                 f"observation distance {-best.similarity:.3f})")
        if self.rule == "elite regression":
            lines = [
                f"Why {_vector(self.action)}?",
                f"My action combines the actions I took in the {len(self.evidence)} most similar states of my best "
                "episodes (the finished episodes of highest return in my memory): a locally weighted linear regression "
                "of the action on the state, evaluated here, i.e. the sum of weight * action over the rows below "
                "(the weights sum to 1; the result clipped to the action bounds). "
                f"The largest weight, {best.weight:.3f}, is on {where}.",
            ]
            if self.correction is None:
                lines.append(f"Sum of weight * stored action (scaled to [-1, 1]): {_vector(self.weighted_sum)}; clipped to "
                             f"[-1, 1]: {_vector(self.scaled_action)}; in the env's bounds: {_vector(self.action)}.")
            else:
                lines.append(
                    f"Sum of weight * stored action (scaled to [-1, 1]): {_vector(self.weighted_sum)}; plus my linear "
                    f"correction of the state, M z = {_vector(self.correction)} (z: this state standardised by my best "
                    "episodes' mean and std; M: the matrix random search has learnt from my exploring episodes' returns); "
                    f"together {_vector(self.weighted_sum + self.correction)}; clipped to [-1, 1]: "
                    f"{_vector(self.scaled_action)}; in the env's bounds: {_vector(self.action)}.")
        else:
            lines = [
                f"Why {_vector(self.action)}?",
                "I chose this action because it is what I did in the most similar state of my best episodes "
                f"(the finished episodes of highest return in my memory): {where}, where it earned a reward of "
                f"{best.reward:.3f} and is worth q = {best.q:.3f}.",
            ]
        lines.append(f"The {len(self.evidence)} nearest states of my best episodes:")
        lines.append(f"  {'':1}{'rank':>4} {'key':>8} {'distance':>10} {'weight':>7} {'q':>10} {'reward':>9} "
                     f"{'episode:step':>13} {'ep. return':>10}  action")
        for e in self.evidence:
            mark = "*" if e.rank == best.rank else " "
            weight = (1.0 if e.rank == best.rank else 0.0) if e.weight is None else e.weight
            lines.append(
                f"  {mark}{e.rank + 1:>4} {e.key:>8} {-e.similarity:>10.4f} {weight:>7.3f} {e.q:>10.3f} {e.reward:>9.3f} "
                f"{f'{e.episode_id}:{e.episode_step}':>13} {self.elite_returns[e.rank]:>10.1f}  {_vector(e.action)}"
            )
        lines.append("(* = the row of largest weight" + ("." if self.rule == "elite regression" else ": the nearest state of my best episodes, whose action I repeat.") + ")")
        return "\n".join(lines)

    def _weighted_text(self) -> str:
        """A rule of the memory's nearest rows that combines their actions (``Decision.weights``)."""
        best = self.chosen
        assert best is not None
        lines = [
            f"Why {_vector(self.action)}?",
            f"My action combines the actions I took in the {len(self.evidence)} most similar states of my memory "
            f"(rule {self.rule!r}): the sum of weight * stored action over the rows below (the weights sum to 1; the "
            f"result clipped to the action bounds). The largest weight, {best.weight:.3f}, is on memory row {best.key} "
            f"(episode {best.episode_id}, step {best.episode_step}, similarity {best.similarity:.3f}).",
            f"Sum of weight * stored action (scaled to [-1, 1]): {_vector(self.weighted_sum)}; clipped to [-1, 1]: "
            f"{_vector(self.scaled_action)}; in the env's bounds: {_vector(self.action)}.",
            f"  {'':1}{'rank':>4} {'key':>8} {'similarity':>10} {'weight':>7} {'q':>10} {'reward':>9} {'episode:step':>13}  action",
        ]
        for e in self.evidence:
            mark = "*" if e.rank == best.rank else " "
            lines.append(f"  {mark}{e.rank + 1:>4} {e.key:>8} {e.similarity:>10.4f} {e.weight:>7.3f} {e.q:>10.3f} "
                         f"{e.reward:>9.3f} {f'{e.episode_id}:{e.episode_step}':>13}  {_vector(e.action)}")
        lines.append("(* = the row of largest weight.)")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """Plain lists, numbers and strings (JSON-ready)."""
        return {
            "rule": self.rule,
            "combination": self.combination,
            "n_neighbors": self.n_neighbors,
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


def choice_rule(policy: ANQPolicy) -> str:
    """In words, how the deterministic policy forms its action (the report and the viewer say it)."""
    rule = policy.acting_rule
    elite = getattr(rule, "elite", None)
    if elite is None:
        return ("in each state it retrieves the most similar past states and repeats the action taken in the one "
                "worth the most (the highest q)")
    if getattr(rule, "correction", None) is not None:
        return (f"in each state it combines the actions taken in the {rule.elite_neighbors} most similar states of its "  # type: ignore[attr-defined]
                f"{elite.n_episodes} best stored episodes (a locally weighted regression on the state: the weighted sum "
                "of their stored actions) and adds a linear correction of the state, M z, that random search learnt "
                f"from its exploring episodes' returns ({rule.updates} updates), clipped to the action bounds")  # type: ignore[attr-defined]
    if rule.elite_neighbors > 1:  # type: ignore[attr-defined]
        return (f"in each state it combines the actions taken in the {rule.elite_neighbors} most similar states of its "  # type: ignore[attr-defined]
                f"{elite.n_episodes} best stored episodes (a locally weighted regression on the state: the action is "
                "the weighted sum of their stored actions, clipped to the action bounds)")
    return (f"in each state it repeats the action taken in the most similar state of its {elite.n_episodes} "
            "best stored episodes")


def _vector(values: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in np.asarray(values).reshape(-1)) + "]"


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

    found = keys >= 0
    rows = memory.get(keys[found])  # one GET for the whole batch, rows in (observation, rank) order
    all_evidence = _evidence_rows(rows, decision.similarities[found], policy)
    if decision.weights is not None:
        for row, weight in zip(all_evidence, decision.weights[found].tolist()):
            row.weight = weight
    reason = NO_INDEX_REASON if not memory.is_indexed else NO_NEIGHBOUR_REASON
    elite = getattr(policy.acting_rule, "elite", None) if decision.rule.startswith("elite") else None
    returns_of = {} if elite is None else dict(zip(elite.keys.tolist(), elite.returns.tolist()))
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
                elite_returns=tuple(returns_of[e.key] for e in evidence) if returns_of else (),
                n_neighbors=keys.shape[1], scaled_action=decision.actions[i],
                weighted_sum=None if decision.weighted_sum is None else decision.weighted_sum[i],
                correction=None if decision.correction is None else decision.correction[i]))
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

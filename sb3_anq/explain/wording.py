"""
How the report and the viewer word and mark what they show: the colours of the chosen and the other
rows, the names of observation dimensions, a decision's parts named after the rule's own
description (:meth:`~sb3_anq.anq.acting.ActingRule.describe`), and the sentence that forms a step's
action from its rows, with every number needed to redo it.

Units, the same in every place: an action taken (the step's, or a row's stored one) is in the env's
bounds; how a combining rule formed the action (weights times scaled stored actions, their sum, a
correction, the clip) is in scaled units, the bounds mapped to [-1, 1], where the rule computes;
each place says which.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_anq.anq.acting.base import RuleDescription

if TYPE_CHECKING:
    from sb3_anq.anq.acting.base import ActingRule
    from sb3_anq.explain.explanation import Explanation

CHOSEN_COLOUR = "#d62728"
OTHER_COLOUR = "#1f77b4"

#: What each observation dimension is, where gymnasium's docs say (keyed by the env id without its
#: version); a dimension count that differs (other env kwargs) falls back to ``obs[i]``.
_JOINTS_2D = ("z of the torso", "angle of the torso")
OBSERVATION_NAMES: dict[str, tuple[str, ...]] = {
    "Pendulum": ("cos(theta)", "sin(theta)", "angular velocity"),
    "MountainCarContinuous": ("position", "velocity"),
    "InvertedPendulum": ("cart position", "pole angle", "cart velocity", "pole angular velocity"),
    "Hopper": (*_JOINTS_2D, "thigh angle", "leg angle", "foot angle", "x velocity of the torso", "z velocity of the torso",
               "angular velocity of the torso", "thigh angular velocity", "leg angular velocity", "foot angular velocity"),
    "Walker2d": (*_JOINTS_2D, "right thigh angle", "right leg angle", "right foot angle", "left thigh angle", "left leg angle",
                 "left foot angle", "x velocity of the torso", "z velocity of the torso", "angular velocity of the torso",
                 "right thigh angular velocity", "right leg angular velocity", "right foot angular velocity",
                 "left thigh angular velocity", "left leg angular velocity", "left foot angular velocity"),
    "HalfCheetah": ("z of the front tip", "angle of the front tip", "back thigh angle", "back shin angle", "back foot angle",
                    "front thigh angle", "front shin angle", "front foot angle", "x velocity of the front tip",
                    "z velocity of the front tip", "angular velocity of the front tip", "back thigh angular velocity",
                    "back shin angular velocity", "back foot angular velocity", "front thigh angular velocity",
                    "front shin angular velocity", "front foot angular velocity"),
}


def observation_names(env_id: str, dim: int) -> list[str]:
    """A name for each of the ``dim`` observation dimensions of ``env_id``: gymnasium's where known, else ``obs[i]``."""
    names = OBSERVATION_NAMES.get(env_id.split("/")[-1].split("-v")[0], ())
    return list(names) if len(names) == dim else [f"obs[{i}]" for i in range(dim)]


def observation_legend(env_id: str, dim: int) -> str:
    """The dimensions of the observation plots, in words (under the cards)."""
    names = observation_names(env_id, dim)
    if names[0] == "obs[0]":
        return f"the bars are obs[0] to obs[{dim - 1}], left to right"
    return "the bars are " + ", ".join(f"{i} {name}" for i, name in enumerate(names))


@dataclass(frozen=True)
class Terms:
    """How the pages name a decision's parts: the rule's description, and whether the action combines rows."""

    words: RuleDescription
    combines: bool

    @classmethod
    def of(cls, explanation: Explanation) -> Terms:
        return cls(explanation.description, explanation.combines)

    @property
    def chosen(self) -> str:
        return "largest weight" if self.combines else "chosen"

    @property
    def nearness(self) -> str:
        return self.words.nearness

    def near(self, similarity: float) -> float:
        """The number shown for a row's nearness (the similarity, or a distance: ``nearness_sign`` times it)."""
        return self.words.nearness_sign * similarity

    @property
    def red_row(self) -> str:
        if self.combines:
            return "the row of largest weight in the combination (red)"
        return f"the retrieved row whose action was repeated, {self.words.chosen} (red)"


def episode_terms(explanations: list[Explanation], rule: ActingRule) -> Terms:
    """The terms of an episode: those of its first step with evidence (the rule's own words where none had)."""
    first = next((e for e in explanations if not e.random), None)
    return Terms.of(first) if first is not None else Terms(rule.describe(), False)


def combination_html(explanation: Explanation, action_space: Any) -> str:
    """
    The sentence that forms the step's action from its rows (the report's and the viewer's), with
    every number needed to redo it: under a combining rule the weights' sum, the sum of weight times
    scaled stored action, the correction, the clip (scaled units) and the action in the env's bounds.
    """
    words, n, best = explanation.description, len(explanation.evidence), explanation.chosen
    assert best is not None
    if not explanation.combines:
        return (f'<p class="combination"><b>How the action was formed:</b> it is the stored action of row #{best.rank + 1} '
                f"(*, red; weight 1, every other row 0), {html.escape(words.chosen)}, of the {n} {html.escape(words.evidence)}: "
                f'<b class="action">{fmt(explanation.action, 4)}</b> in the env\'s bounds.</p>')
    weighted_sum, scaled = explanation.weighted_sum, explanation.scaled_action
    assert weighted_sum is not None and scaled is not None
    before_clip = weighted_sum if explanation.correction is None else weighted_sum + explanation.correction
    correction = "" if explanation.correction is None else (
        f", plus {html.escape(words.correction_note)}, {html.escape(words.correction)} = "
        f'<b class="correction">{fmt(explanation.correction, 4)}</b>, together {fmt(before_clip, 4)}')
    clipped = bool((np.abs(before_clip) > 1).any())
    return (
        f'<p class="combination"><b>How the action was formed:</b> a weighted combination of the stored actions of these {n} '
        f"rows ({html.escape(words.weights)}; the weights sum to {explanation.weights.sum():.4f}), in scaled units (the "
        f"action bounds {bounds(action_space.low, action_space.high)} mapped to [-1, 1], where the rule computes): "
        f'&Sigma; weight &times; scaled stored action = <b class="weighted-sum">{fmt(weighted_sum, 4)}</b>{correction}, '
        f'clipped to [-1, 1]{"" if clipped else " (nothing to clip)"}: <b class="scaled-action">{fmt(scaled, 4)}</b>, which '
        f'in the env\'s bounds is the action taken, <b class="action">{fmt(explanation.action, 4)}</b>. The row of largest '
        f"weight (*, red) is #{best.rank + 1}; its own stored action is not the action.</p>")


def bounds(low: np.ndarray, high: np.ndarray) -> str:
    """The action bounds: ``[low, high]`` when every dimension has the same, else per dimension."""
    low, high = np.asarray(low).reshape(-1), np.asarray(high).reshape(-1)
    if (low == low[0]).all() and (high == high[0]).all():
        return f"[{low[0]:.2f}, {high[0]:.2f}]" + (" in every dimension" if len(low) > 1 else "")
    return f"{fmt(low)} to {fmt(high)}"


def fmt(values: np.ndarray, digits: int = 2) -> str:
    """A vector as the pages print it, HTML-escaped."""
    return html.escape("[" + ", ".join(f"{v:.{digits}f}" for v in np.asarray(values).reshape(-1)) + "]")

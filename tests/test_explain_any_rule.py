"""
Any acting rule is explained exactly from its decision alone: a rule defined here, named by its
import path, that combines several rows with weights (which need not sum to 1) and adds a
correction. Its text, its report and its viewer data show numbers that reproduce the action the
policy takes (fidelity from the shown evidence), in the units each says, and the rule's own words.
"""

from __future__ import annotations

import html
import json
import re

import numpy as np
import pytest
from conftest import TINY
from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ
from sb3_anq.anq.acting import ActingRule, BestQ, Decision, RuleDescription
from sb3_anq.explain import write_report, write_viewer
from sb3_anq.explain.episode import run_episode

ENV_ID = "Pendulum-v1"  # action bounds [-2, 2]: scaled and env units differ by a factor of 2
SHIFT = 0.05  # the rules' correction, in scaled units


class QWeighted(ActingRule):
    """
    The action is ``clip(sum_j w_j a_j + SHIFT)`` over the nearest rows, ``w`` 0.9 times a softmax of
    their q: weights that sum to 0.9, not 1, so that only sums in scaled units make the action.
    The paper's rule acts where a row has no neighbour.
    """

    name = "q-weighted"

    def __init__(self, action_space, embed, n_neighbors: int = 10):
        super().__init__(action_space, embed, n_neighbors)
        self.paper = BestQ(action_space, embed, n_neighbors)

    def attach(self, memory, rng=None) -> None:
        super().attach(memory, rng)
        self.paper.attach(memory, rng)

    def act(self, observations: np.ndarray) -> Decision:
        decision = self.paper.act(observations)
        keys = decision.keys
        if (keys < 0).any():
            return decision
        q = self.memory.q_of(keys)
        scores = np.exp((q - q.max(axis=1, keepdims=True)) / max(float(q.std()), 1e-6))
        weights = 0.9 * scores / scores.sum(axis=1, keepdims=True)
        weighted_sum = np.einsum("nk,nka->na", weights, self.memory.action_of(keys))
        correction = np.full_like(weighted_sum, SHIFT)
        actions = np.clip(weighted_sum + correction, -1.0, 1.0).astype(np.float32)
        chosen = keys[np.arange(len(keys)), weights.argmax(axis=1)]
        return Decision(actions, chosen, keys, decision.similarities, self.name, weights.astype(np.float32),
                        weighted_sum, correction)


class DescribedQWeighted(QWeighted):
    """The same rule, in words of its own."""

    name = "described q-weighted"

    def describe(self, decision: Decision | None = None) -> RuleDescription:
        if decision is not None and decision.weights is None:
            return self.paper.describe(decision)
        return RuleDescription(
            policy="in each state it sums the actions of the most similar past states weighted by their q, plus a shift",
            evidence="past states most like this one", weights="nine tenths of a softmax of their q",
            nearness="likeness", nearness_note="likeness: the cosine similarity of the embeddings",
            correction="b", correction_note="my constant shift", facts=(("the shift", f"{SHIFT} (scaled units)"),),
            row_values={"key parity": {key: float(key % 2) for key in decision.keys.reshape(-1).tolist()}}
            if decision is not None else {})


@pytest.fixture(scope="module", params=[QWeighted, DescribedQWeighted], ids=lambda rule: rule.__name__)
def model(request):
    rule = request.param
    settings = {**TINY, "policy_kwargs": {**TINY["policy_kwargs"], "acting_rule": f"{__name__}.{rule.__name__}"}}
    model = ANQ("MlpPolicy", make_vec_env(ENV_ID, n_envs=1, seed=0), seed=0, **settings)
    assert type(model.acting_rule) is rule
    model.learn(600)
    return model


def _unscale(model, scaled):
    low, high = model.action_space.low, model.action_space.high
    return low + 0.5 * (np.asarray(scaled, dtype=np.float64) + 1.0) * (high - low)


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+\.\d+", text)]


def test_the_explanation_is_the_decision(model):
    obs = np.random.default_rng(0).normal(size=(40, 3)).astype(np.float32)
    predicted, _ = model.predict(obs, deterministic=True)
    for why, action in zip(model.explain(obs), predicted):
        assert np.array_equal(why.action, action) and why.rule == model.acting_rule.name and why.combines
        weights = np.array([e.weight for e in why.evidence])
        assert np.isclose(weights.sum(), 0.9, atol=1e-5) and len(why.evidence) == model.n_neighbors
        # the action from the evidence: the rows' weights and scaled stored actions, the correction, the clip
        assert np.allclose(weights @ np.stack([e.scaled_action for e in why.evidence]), why.weighted_sum, atol=1e-6)
        assert np.array_equal(why.scaled_action, np.clip(why.weighted_sum + why.correction, -1, 1).astype(np.float32))
        assert np.array_equal(model.policy.unscale_action(why.scaled_action), why.action)
        assert why.chosen.weight == weights.max()
        symbol = why.description.correction
        assert why.combination == f"action = unscale(clip(sum_j weight_j * scaled_action_j + {symbol}, -1, 1))"


def test_the_text_shows_numbers_that_make_the_action(model):
    why = model.explain(np.array([0.3, -0.9, 0.5], dtype=np.float32))
    text, words = str(why), why.description
    assert f"the {len(why.evidence)} {words.evidence}" in text and words.weights in text and "(the weights sum to 0.900)" in text
    assert f"{words.correction} = [" in text and "In scaled units" in text
    rows = [line for line in text.splitlines() if re.match(r"^  [ *] +\d+ +\d+ ", line)]
    assert len(rows) == len(why.evidence)
    weights = np.array([_numbers(line)[1] for line in rows])
    scaled = np.array([_numbers(line)[-1] for line in rows])  # the last column: the scaled stored action
    printed_sum = _numbers(text.split("scaled stored action is ")[1])[0]
    correction = _numbers(text.split(f"{words.correction} = ")[1])[0]
    printed = _numbers(text.split("in the env's bounds: ")[1])[0]
    assert abs(weights @ scaled - printed_sum) < 1e-3 and correction == round(SHIFT, 4)
    assert abs(_unscale(model, np.clip(weights @ scaled + correction, -1, 1))[0] - printed) < 3e-3
    assert abs(printed - why.action[0]) <= 5e-4


def test_the_report_shows_numbers_that_make_the_action(model, tmp_path):
    summary = write_report(model, ENV_ID, tmp_path / "report.html", n_samples=3, top=2, max_steps=30, render=False)
    page = summary.path.read_text()
    episode = run_episode(model, ENV_ID, max_steps=30)
    words = episode.explanations[0].description
    assert f"<th>how actions are chosen</th><td>{html.escape(words.policy)}</td>" in page
    assert f"<th>rows used per choice</th><td>{model.n_neighbors} (retrieved by {words.nearness}, combined by weight)</td>" in page
    for name, value in words.facts:
        assert f"<th>{name}</th><td>{value}</td>" in page
    sections = page.split("<section><h2>Step ")[1:]
    assert len(sections) == len(summary.sampled_steps) == 3
    for step, section in zip(summary.sampled_steps, sections):
        why = episode.explanations[step]
        rows = re.findall(r'<tr class="row[^"]*" data-key="(\d+)">(.*?)</tr>', section)
        assert [int(key) for key, _ in rows] == [e.key for e in why.evidence]
        weights = np.array([_numbers(re.search(r'<td class="weight">(.*?)</td>', row).group(1))[0] for _, row in rows])
        scaled = np.array([_numbers(re.search(r'<td class="stored-scaled">(.*?)</td>', row).group(1))[0] for _, row in rows])
        shown = {name: _numbers(re.search(rf'<b class="{name}">(.*?)</b>', section).group(1))[0]
                 for name in ("weighted-sum", "correction", "scaled-action", "action")}
        assert abs(weights @ scaled - shown["weighted-sum"]) < 1e-3 and shown["correction"] == round(SHIFT, 4)
        assert abs(np.clip(weights @ scaled + shown["correction"], -1, 1) - shown["scaled-action"]) < 1e-3
        assert abs(_unscale(model, shown["scaled-action"])[0] - shown["action"]) < 2e-4
        assert abs(shown["action"] - why.action[0]) <= 5e-5 + 1e-7
        assert f"{words.correction} = " in section and html.escape(words.weights) in section and "in scaled units" in section
        for name in why.row_values:  # the rule's own columns
            assert f"<th>{name}</th>" in section


def test_the_viewer_data_makes_the_action(model, tmp_path):
    summary = write_viewer(model, ENV_ID, tmp_path / "viewer.html", max_steps=20, top=2, forget_rows=1, render=False)
    text = summary.path.read_text()
    data = json.loads(re.search(r'<script id="anq-data" type="application/json">(.*?)</script>', text, flags=re.S).group(1))
    episode = run_episode(model, ENV_ID, max_steps=20)
    words = episode.explanations[0].description
    assert data["rules"][model.acting_rule.name]["evidence"] == words.evidence
    assert data["rules"][model.acting_rule.name]["correction"] == words.correction
    for step, why in zip(data["steps"], episode.explanations):
        weights = np.array(step["weights"])
        scaled = np.array([data["rows"][str(key)]["scaledAction"] for key in step["keys"]])
        recomputed = weights @ scaled
        assert np.allclose(recomputed, step["weightedSum"], atol=1e-5) and np.allclose(step["correction"], SHIFT)
        clipped = np.clip(recomputed + np.array(step["correction"]), -1, 1)
        assert np.allclose(clipped, step["scaledAction"], atol=1e-5)
        assert np.allclose(_unscale(model, clipped), step["action"], atol=2e-5)
        assert np.allclose(step["action"], why.action, rtol=1e-6, atol=1e-7)
        assert 'class="weighted-sum"' in step["combination"] and html.escape(words.weights) in step["combination"]
        for answer in step["forget"].values():  # what if forgotten: the rule combines again, its weight given
            assert answer["weight"] is not None and answer["rule"] == model.acting_rule.name

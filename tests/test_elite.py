"""The elite acting rule (``acting_rule="elite"``): the policy replays the best finished episodes stored."""

import numpy as np
import pytest
from conftest import TINY
from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ
from sb3_anq.anq.acting import EliteRule
from sb3_anq.memory import KeyValueMemory


def elite(**settings):
    """``policy_kwargs`` of the elite rule with these settings (and TINY's encoder)."""
    return {"policy_kwargs": {**TINY["policy_kwargs"], "acting_rule": "elite", "acting_rule_kwargs": settings}}


@pytest.fixture(scope="module")
def elite_model():
    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **{**TINY, **elite(elite_episodes=2)})
    model.learn(800)
    return model


def test_best_episodes_are_the_finished_ones_of_highest_return():
    memory = KeyValueMemory(100, obs_shape=(1,), action_dim=1)
    # episodes: A return 3 (finished), B return 10 (finished), C return 20 (still running)
    for reward, done in [(1, 0), (2, 1), (5, 0), (5, 1), (10, 0), (10, 0)]:
        memory.append(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.array([reward]), np.array([bool(done)]))
    keys = memory.live_keys()
    positions, returns = memory.best_episodes(keys, 1)
    assert positions.tolist() == [2, 3] and returns.tolist() == [10, 10]
    positions, returns = memory.best_episodes(keys, 5)
    assert positions.tolist() == [0, 1, 2, 3] and returns.tolist() == [3, 3, 10, 10]


def test_the_deterministic_policy_takes_the_nearest_elite_rows_action(elite_model):
    elite = elite_model.acting_rule.elite
    assert elite is not None and len(np.unique(elite.returns)) <= 2
    rows = elite_model.memory.get(elite.keys)
    obs = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    z, points = (obs - elite.mean) / elite.std, (rows["observation"] - elite.mean) / elite.std
    nearest = np.argmin(((z[:, None, :] - points[None]) ** 2).sum(-1), axis=1)
    actions, _ = elite_model.predict(obs, deterministic=True)
    assert np.allclose(actions, elite_model.policy.unscale_action(rows["action"][nearest]), atol=1e-6)
    explanations = elite_model.explain(obs)
    assert [e.chosen.key for e in explanations] == elite.keys[nearest].tolist()
    assert all(np.array_equal(e.action, a) for e, a in zip(explanations, actions))
    assert "best episodes" in str(explanations[0])


class _Envs:
    """A memory stand-in for the rule's draw: ``n_envs`` envs."""

    def __init__(self, n_envs):
        self.n_envs = n_envs


def test_exploring_episodes_draw_whether_they_follow_the_elite(elite_model):
    """The algorithm tells the rule which episodes ended; each env's next episode draws whether it follows the elite."""
    rule = elite_model.acting_rule
    obs = np.random.default_rng(2).normal(size=(20, 3)).astype(np.float32)
    by_q, from_elite = rule.paper.act(obs), rule.act(obs)
    assert by_q.rule == "q" and from_elite.rule == "elite"
    assert set(rule.elite.keys.tolist()) >= set(from_elite.chosen.tolist())
    assert not set(rule.elite.keys.tolist()) >= set(by_q.chosen.tolist())
    memory, following = rule.memory, rule.following
    try:
        rule.memory = _Envs(20)
        rng_state = rule.rng.bit_generator.state
        rule.episodes_ended(np.arange(20), np.arange(20), np.zeros(20))
        rule.rng.bit_generator.state = rng_state
        mask = rule.rng.random(20) < rule.elite_fraction  # the draw the episode ends made, one per new episode
        assert np.array_equal(rule.following, mask) and 0 < mask.sum() < 20
        explored = rule.explore(obs)
        assert np.array_equal(explored[mask], from_elite.actions[mask])
        assert np.array_equal(explored[~mask], by_q.actions[~mask])
        state = rule.rng.bit_generator.state
        rule.explore(obs)  # no episode ended: no draw, the same envs follow
        assert rule.rng.bit_generator.state == state and np.array_equal(rule.following, mask)
    finally:
        rule.memory, rule.following = memory, following


def test_forgetting_an_elite_row_removes_it_from_the_elite(tmp_path):
    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1, seed=0), seed=0, **{**TINY, **elite(elite_episodes=1)})
    model.learn(400)
    obs = np.zeros((1, 3), np.float32)
    chosen = model.explain(obs[0]).chosen.key
    model.forget([chosen])
    assert chosen not in model.acting_rule.elite.keys and model.explain(obs[0]).chosen.key != chosen


def test_elite_settings_are_checked():
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    for name, value in [("elite_episodes", -1), ("elite_neighbors", 0), ("elite_fraction", 1.5)]:
        with pytest.raises(ValueError, match=name):
            ANQ("MlpPolicy", env, **{**TINY, **elite(**{name: value})})
    with pytest.raises(ValueError, match="acting_rule must be one of"):
        ANQ("MlpPolicy", env, **{**TINY, "policy_kwargs": {"acting_rule": "best"}})
    with pytest.raises(ValueError, match="cannot import it"):
        ANQ("MlpPolicy", env, **{**TINY, "policy_kwargs": {"acting_rule": "sb3_anq.anq.acting.NoSuchRule"}})


def test_a_rule_is_named_by_its_import_path():
    """A zoo entry's policy_kwargs string names a rule of its own by its import path."""
    model = ANQ("MlpPolicy", "Pendulum-v1", **{**TINY, "policy_kwargs": {"acting_rule": "sb3_anq.anq.acting.EliteRule"}})
    assert type(model.acting_rule) is EliteRule


def test_the_regression_over_elite_rows_is_an_exact_combination_of_stored_actions(elite_model):
    """elite_neighbors > 1: action = clip(sum_j w_j a_j) with the weights the explanation reports."""
    rule = elite_model.acting_rule
    rule.elite_neighbors = 8  # more than n_neighbors (5)
    try:
        obs = np.random.default_rng(3).normal(size=(30, 3)).astype(np.float32)
        actions, _ = elite_model.predict(obs, deterministic=True)
        for explanation, action in zip(elite_model.explain(obs), actions):
            assert explanation.rule == "elite regression" and len(explanation.evidence) == 8
            weights = np.array([e.weight for e in explanation.evidence])
            combined = np.clip(weights @ np.stack([e.scaled_action for e in explanation.evidence]), -1, 1)
            assert np.isclose(weights.sum(), 1.0, atol=1e-4)
            assert np.allclose(elite_model.policy.unscale_action(combined), action, atol=1e-5)
            assert np.array_equal(explanation.action, action)
            assert explanation.chosen.weight == weights.max() and explanation.n_neighbors == 8
            # the sum before the clip, from the rows' float32 weights and stored actions, and the clip itself
            assert np.allclose(weights @ np.stack([e.scaled_action for e in explanation.evidence]),
                               explanation.weighted_sum, atol=1e-5)
            assert np.array_equal(np.clip(explanation.weighted_sum, -1, 1).astype(np.float32), explanation.scaled_action)
            assert np.array_equal(explanation.weights, weights)
        assert "locally weighted linear regression" in str(explanation) and "clipped to [-1, 1]" in str(explanation)
        assert explanation.to_dict()["combination"].startswith("action = unscale(clip(sum_j")
        decision = elite_model.policy.choose(obs)
        assert decision.keys.shape == (30, 8) and np.allclose(decision.weights.sum(axis=1), 1.0, atol=1e-4)
    finally:
        rule.elite_neighbors = 1


def test_two_envs_learn_with_an_elite_regression():
    model = ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0), seed=0,
                **{**TINY, "train_freq": 100, **elite(elite_episodes=2, elite_neighbors=8)})
    model.learn(800)
    rule = model.acting_rule
    assert isinstance(rule, EliteRule) and rule.elite is not None and rule.elite_neighbors == 8
    assert rule is model.policy.acting_rule and len(rule.following) == 2


def test_the_report_says_how_actions_are_chosen(elite_model, tmp_path):
    from sb3_anq.explain.report import write_report

    write_report(elite_model, "Pendulum-v1", tmp_path / "report.html", n_samples=2, top=2, max_steps=20)
    page = (tmp_path / "report.html").read_text()
    assert "repeats the action taken in the most similar state of its 2 best stored episodes" in page
    assert elite_model.acting_rule.elite.n_episodes == 2


def test_the_viewers_what_if_forgotten_follows_the_elite(elite_model):
    """Forgetting an elite row changes an elite choice: the viewer's answer equals ANQ.forget + explain."""
    import copy

    from sb3_anq.explain.viewer import forget_each

    obs = np.random.default_rng(4).normal(size=(3, 3)).astype(np.float32)
    explanations = elite_model.explain(obs)
    answers, _ = forget_each(elite_model.policy, explanations, [0, 1, 2], 1)
    for step, explanation in enumerate(explanations):
        key = explanation.chosen.key
        model = copy.deepcopy(elite_model)
        model.forget([key])
        assert answers[step][key]["chosen"] == model.explain(obs[step]).chosen.key != key
        assert answers[step][key]["action"] == model.explain(obs[step]).action.tolist()
    assert elite_model.explain(obs[0]).chosen.key == explanations[0].chosen.key  # the model is untouched


def test_the_regression_weights_are_the_weighted_ridge_solution(elite_model):
    """``regression_weights`` against the textbook formula, one observation at a time."""
    elite, k = elite_model.acting_rule.elite, 6
    obs = np.random.default_rng(4).normal(size=(12, 3)).astype(np.float32)
    near, distances, weights = elite.regression_weights(obs, k)
    points = (elite.observations.astype(np.float64) - elite.mean) / elite.std
    for i, z in enumerate(elite.standardize(obs)):
        d = np.linalg.norm(points - z, axis=1)
        order = np.argsort(d, kind="stable")[:k]
        assert np.array_equal(near[i], order) and np.allclose(distances[i], d[order], atol=1e-5)
        # the fit itself, on the rows and distances found (float32 points, as the policy keeps them)
        x = np.hstack([np.ones((k, 1)), elite._points[near[i]].astype(np.float64) - z])
        w = np.diag((1 - np.minimum(distances[i] / (max(distances[i][-1], 1e-9) * 1.0001), 1.0) ** 3) ** 3)
        penalty = np.eye(x.shape[1]) * 1.0
        penalty[0, 0] = 0.0
        expected = np.linalg.solve(x.T @ w @ x + penalty, x.T @ w)[0]
        assert np.allclose(weights[i], expected, rtol=1e-9, atol=1e-12)

"""
The elite regression with an ARS correction (``acting_rule="elite_ars"``): ``clip(sum_j w_j (a_j - c_j) + M z)``,
``c_j`` the correction row j's action was taken with; the pairs run without noise, scored with the offset.
"""

import numpy as np
import pytest
from conftest import TINY
from stable_baselines3.common.env_util import make_vec_env

from sb3_anq import ANQ
from sb3_anq.anq.acting import EliteARS, EliteRule
from sb3_anq.explain import fidelity

ARS = dict(elite_episodes=2, elite_neighbors=4, n_directions=2, top_directions=1, step_size=0.05)


def ars_model(n_envs=1, **kwargs):
    settings = {**TINY, "policy_kwargs": {**TINY["policy_kwargs"], "acting_rule": "elite_ars", "acting_rule_kwargs": {**ARS, **kwargs}}}
    return ANQ("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0), seed=0, **settings)


@pytest.fixture(scope="module")
def model():
    model = ars_model()
    model.learn(2400)  # 12 episodes of 200 steps; a batch is 4 of them
    return model


def test_the_correction_is_updated_from_antithetic_returns_and_acts_on_top_of_the_base_actions(model):
    rule, memory = model.acting_rule, model.memory
    assert isinstance(rule, EliteARS) and rule.updates >= 1 and np.abs(rule.correction).sum() > 0
    taken_with = rule.taken_with[rule.elite.keys % memory.capacity]
    assert (np.abs(taken_with).sum(axis=1) > 0).any()  # some elite rows were taken under a correction
    obs = np.random.default_rng(1).normal(size=(20, 3)).astype(np.float32)
    decision = rule.act(obs)
    near, _, weights = rule.elite.regression_weights(obs, rule.elite_neighbors)
    stored = memory.action_of(rule.elite.keys)
    assert np.array_equal(rule.elite.actions, stored)
    base = np.einsum("nk,nka->na", weights, (stored - taken_with)[near])
    correction = rule.elite.standardize(obs) @ rule.correction.T
    assert np.array_equal(decision.actions, np.clip(base + correction, -1, 1).astype(np.float32))
    assert np.allclose(decision.weighted_sum, np.einsum("nk,nka->na", weights, stored[near]))
    assert np.allclose(decision.correction, correction - np.einsum("nk,nka->na", weights, taken_with[near]))


def test_each_explored_row_records_the_correction_its_action_was_taken_with():
    """A pair's episode runs without noise: its stored actions are exactly the regression of the base actions plus (M +- nu delta) z."""
    model = ars_model()
    model.learn(2300)  # half-way through an episode of 200 steps
    while not model.acting_rule.running:  # until that episode runs a side of a pair
        model.learn(200, reset_num_timesteps=False)
    rule, memory = model.acting_rule, model.memory
    env, (direction, side) = next(iter(rule.running.items()))
    episode = int(memory.current_episodes()[env])
    rows = np.flatnonzero(memory.alive & (memory.episode_ids == episode))
    assert len(rows) > 0
    obs = memory.observations[rows].reshape(len(rows), -1)
    gains = rule.correction + (1.0, -1.0)[side] * rule.exploration * rule.directions[direction]
    *_, added, before_clip = rule._regression(obs, np.repeat(gains[None], len(obs), axis=0))
    assert np.allclose(memory.actions[rows].reshape(len(rows), -1), np.clip(before_clip, -1, 1), atol=1e-6)
    assert np.allclose(rule.taken_with[rows], added, atol=1e-6)


def test_a_perturbed_episode_is_scored_by_its_return_plus_the_offset_per_step():
    rule = ars_model(alive_bonus_offset=-1.0)
    rule.learn(1000)
    rule, memory = rule.acting_rule, rule.memory
    episode = int(memory.episode_ids[memory.alive].min())
    rows = memory.alive & (memory.episode_ids == episode)
    by_hand = sum(float(r) for r in memory.rewards[rows]) - 1.0 * int(rows.sum())
    assert rows.sum() == 200 and rule.score(episode, memory.episode_return(episode)) == pytest.approx(by_hand, abs=1e-9)


def test_an_update_follows_ars_v2t_from_the_batchs_returns():
    rule = EliteARS(None, None, elite_neighbors=2, n_directions=3, top_directions=2, step_size=0.1)
    rule.rng, rule.correction = np.random.default_rng(0), np.zeros((1, 2))
    rule._new_batch()
    directions = rule.directions.copy()
    rule.results[:] = [[5.0, 1.0], [0.0, 0.0], [2.0, 9.0]]  # the best two by max(r+, r-): directions 2 and 0
    rule._update()
    sigma = np.std([2.0, 9.0, 5.0, 1.0])
    expected = 0.1 / (2 * sigma) * ((2.0 - 9.0) * directions[2] + (5.0 - 1.0) * directions[0])
    assert np.allclose(rule.correction, expected) and rule.updates == 1 and len(rule.pending) == 6


def test_the_explanation_gives_the_action_with_its_correction(model):
    obs = np.random.default_rng(2).normal(size=(10, 3)).astype(np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    for explanation, action in zip(model.explain(obs), actions):
        assert np.array_equal(explanation.action, action) and explanation.correction is not None
        weights = np.array([e.weight for e in explanation.evidence])
        weighted_sum = weights @ np.stack([e.scaled_action for e in explanation.evidence])
        assert np.allclose(weighted_sum, explanation.weighted_sum, atol=1e-5)
        assert np.array_equal(np.clip(explanation.weighted_sum + explanation.correction, -1, 1).astype(np.float32),
                              explanation.scaled_action)
    assert "(M z - sum_j weight_j c_j) = [" in str(explanation)
    assert explanation.to_dict()["combination"].endswith("+ (M z - sum_j weight_j c_j), -1, 1))")
    assert float(fidelity(model, "Pendulum-v1", n_steps=50, seed=0)) == 1.0


def test_the_report_and_the_viewer_show_the_correction(model, tmp_path):
    from sb3_anq.explain.report import write_report
    from sb3_anq.explain.viewer import write_viewer

    write_report(model, "Pendulum-v1", tmp_path / "report.html", n_samples=2, top=2, max_steps=20)
    page = (tmp_path / "report.html").read_text()
    assert "adds a linear correction of the state, M z" in page and 'class="correction"' in page
    write_viewer(model, "Pendulum-v1", tmp_path / "viewer.html", max_steps=20)
    assert '"correction":[' in (tmp_path / "viewer.html").read_text()


def test_the_correction_is_in_scaled_units_everywhere(model, tmp_path):
    """
    ``why.correction``, the text's ``M z``, the report's and the viewer's are one number, in scaled
    units ([-1, 1], where the rule sums): on Pendulum-v1 (bounds [-2, 2]) the env's units would be
    twice it. Each place says so.
    """
    import json
    import re

    from sb3_anq.explain.episode import run_episode
    from sb3_anq.explain.report import write_report
    from sb3_anq.explain.viewer import write_viewer

    assert np.allclose(model.action_space.high, 2.0)
    numbers = lambda text: [float(x) for x in re.findall(r"-?\d+\.\d+", text)]  # noqa: E731
    episode = run_episode(model, "Pendulum-v1", max_steps=20)
    why = episode.explanations[0]
    assert np.abs(why.correction).max() > 1e-3  # large enough for a factor of 2 to show at 4 decimals
    text = str(why)
    assert "In scaled units" in text and np.allclose(numbers(text.split("c_j) = ")[1])[0], why.correction, atol=5e-5)
    summary = write_report(model, "Pendulum-v1", tmp_path / "report.html", n_samples=2, top=2, max_steps=20, render=False)
    sections = summary.path.read_text().split("<section><h2>Step ")[1:]
    for step, section in zip(summary.sampled_steps, sections):
        shown = numbers(re.search(r'<b class="correction">(.*?)</b>', section).group(1))
        assert np.allclose(shown, episode.explanations[step].correction, atol=5e-5) and "in scaled units" in section
    viewer = write_viewer(model, "Pendulum-v1", tmp_path / "viewer.html", max_steps=20, render=False, forget_rows=0)
    data = json.loads(re.search(r'<script id="anq-data" type="application/json">(.*?)</script>', viewer.path.read_text(),
                                flags=re.S).group(1))
    for step, explanation in zip(data["steps"], episode.explanations):
        assert np.allclose(step["correction"], explanation.correction, rtol=1e-6, atol=1e-9)
        assert np.allclose(step["weightedSum"], explanation.weighted_sum, rtol=1e-6, atol=1e-9)
        assert "in scaled units" in step["combination"]


def test_saving_keeps_the_correction_and_learning_goes_on_after_a_load(model, tmp_path):
    model.save(tmp_path / "ars.zip")
    loaded = ANQ.load(tmp_path / "ars.zip", env=make_vec_env("Pendulum-v1", n_envs=1, seed=1))
    obs = np.random.default_rng(3).normal(size=(5, 3)).astype(np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert np.array_equal(loaded.acting_rule.taken_with, model.acting_rule.taken_with)
    updates = loaded.acting_rule.updates
    loaded.learn(1600, reset_num_timesteps=False)
    assert loaded.acting_rule.updates > updates


def test_two_envs_run_sides_of_the_pairs():
    model = ars_model(n_envs=2)
    model.learn(2400)
    assert model.acting_rule.updates >= 1


def test_settings_are_checked():
    with pytest.raises(ValueError, match="elite_neighbors must be at least 2"):
        ars_model(elite_neighbors=1)
    with pytest.raises(ValueError, match="top_directions must lie in"):
        ars_model(top_directions=3)
    with pytest.raises(ValueError, match="step_size must be positive"):
        ars_model(step_size=0.0)
    with pytest.raises(ValueError, match="alive_bonus_offset must be a finite number"):
        ars_model(alive_bonus_offset=float("nan"))


def test_a_state_saved_before_the_corrections_were_recorded_loads_as_taken_without_one(model):
    rule = model.acting_rule
    state = {key: value for key, value in rule.state_dict().items() if key != "taken_with"}
    old = EliteARS(model.action_space, model.policy.embed, model.policy.n_neighbors, **ARS)
    old.attach(model.memory, np.random.default_rng(0))
    old.load_state_dict(state)
    assert old.taken_with is None and np.array_equal(old._replayed, model.memory.action_of(rule.elite.keys))
    obs = np.random.default_rng(4).normal(size=(5, 3)).astype(np.float32)
    assert old.act(obs).actions.shape == (5, 1)

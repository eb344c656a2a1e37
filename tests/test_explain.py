"""Explanations (issue 4): fidelity by construction, evidence = memory rows, reports, forgetting."""

import base64
import io
import json
import os
import re

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from conftest import SMALL
from PIL import Image
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_anq import ANQ
from sb3_anq.explain import Explanation, explain, fidelity, write_report
from sb3_anq.explain.__main__ import main

ENV_ID = "InvertedPendulum-v4"  # its observation is concat(qpos, qvel): the stored sim state must equal s_t


@pytest.fixture(scope="module")
def saved_agent(tmp_path_factory):
    """A tiny trained InvertedPendulum agent, saved once; tests that change it load their own copy."""
    model = ANQ("MlpPolicy", ENV_ID, seed=0, **SMALL)
    model.learn(1_500)
    path = tmp_path_factory.mktemp("agent") / "anq.zip"
    model.save(path)
    return model, path


def _observations(model, n, seed=0):
    """States near the ones the agent saw (and some far from them)."""
    rng = np.random.default_rng(seed)
    stored = model.memory.get(model.memory.live_keys())["observation"]
    near = stored[rng.integers(0, len(stored), n)] + rng.normal(scale=0.05, size=(n, stored.shape[1]))
    near[: n // 10] = rng.normal(scale=3.0, size=(n // 10, stored.shape[1]))
    return near.astype(np.float32)


def _assert_explain_is_predict(model, n, seed=0):
    obs = _observations(model, n, seed)
    explanations = model.explain(obs)
    assert isinstance(explanations, list) and len(explanations) == n
    assert not any(e.random for e in explanations)
    predicted, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(np.stack([e.action for e in explanations]), predicted)
    for single in obs[:200]:  # one observation at a time, as an agent acts
        explanation = model.explain(single)
        assert isinstance(explanation, Explanation)
        np.testing.assert_array_equal(explanation.action, model.predict(single, deterministic=True)[0])


def test_explain_action_is_predict_exactly(saved_agent, tmp_path):
    model, path = saved_agent
    _assert_explain_is_predict(model, 3_000)
    loaded = ANQ.load(path, env=make_vec_env(ENV_ID, n_envs=1, seed=1))
    keys = model.memory.live_keys()
    np.testing.assert_array_equal(loaded.memory.get(keys)["sim_state"], model.memory.get(keys)["sim_state"])
    _assert_explain_is_predict(loaded, 3_000, seed=1)
    loaded.learn(1_000, reset_num_timesteps=False)  # two more learning phases: new rows, new q, new index
    assert loaded._n_learning_phases == 5
    _assert_explain_is_predict(loaded, 3_000, seed=2)
    result = fidelity(loaded, ENV_ID, n_steps=300, seed=0)
    assert result.agreement == 1.0 and result.n_checked == 300 and result.n_random == 0
    assert result.max_abs_difference == 0.0


def test_evidence_rows_are_the_memory_rows(saved_agent):
    model, _ = saved_agent
    obs = _observations(model, 100, seed=3)
    keys, sims = model.acting_rule.neighbors(obs)
    for i, explanation in enumerate(model.explain(obs)):
        evidence_keys = np.array([e.key for e in explanation.evidence])
        np.testing.assert_array_equal(evidence_keys, keys[i])  # all retrieved rows, best first
        np.testing.assert_allclose([e.similarity for e in explanation.evidence], sims[i], rtol=0, atol=1e-6)
        assert np.all(np.diff([e.similarity for e in explanation.evidence]) <= 1e-6)
        rows = model.memory.get(evidence_keys)
        for j, e in enumerate(explanation.evidence):
            assert e.rank == j
            np.testing.assert_array_equal(e.observation, rows["observation"][j])
            np.testing.assert_array_equal(e.next_observation, rows["next_observation"][j])
            np.testing.assert_array_equal(e.scaled_action, rows["action"][j])
            np.testing.assert_array_equal(e.action, model.policy.unscale_action(rows["action"][j]))
            for field, column in (("reward", "reward"), ("q", "q"), ("episode_id", "episode_id"),
                                  ("episode_step", "episode_step"), ("timestep", "timestep"), ("env_index", "env_index")):
                assert getattr(e, field) == rows[column][j], field
            # the simulator state is that of s_t (captured before env.step), i.e. the observation here
            np.testing.assert_allclose(e.sim_state, rows["sim_state"][j])
            np.testing.assert_allclose(e.sim_state, e.observation, atol=1e-6)
        chosen = explanation.chosen
        assert chosen.q == max(e.q for e in explanation.evidence)  # eq. (9)
        np.testing.assert_array_equal(explanation.action, chosen.action)


def test_plain_language_and_json(saved_agent):
    model, _ = saved_agent
    explanation = model.explain(_observations(model, 1, seed=4)[0])
    text = str(explanation)
    n = len(explanation.evidence)
    assert f"because in {n} similar past states" in text
    assert f"memory row {explanation.chosen.key}" in text and f"q = {explanation.chosen.q:.3f}" in text
    assert text.count("\n") >= n + 3  # one table line per retrieved row
    data = json.loads(explanation.to_json())
    assert data["action"] == explanation.action.tolist()
    assert data["chosen"]["key"] == explanation.chosen.key and data["chosen_rank"] == explanation.chosen_rank
    assert [row["key"] for row in data["evidence"]] == [e.key for e in explanation.evidence]
    assert data["evidence"][0]["observation"] == explanation.evidence[0].observation.tolist()
    assert data["text"] == text


def test_before_the_first_index_the_explanation_says_random():
    model = ANQ("MlpPolicy", ENV_ID, seed=0, **SMALL)
    explanation = model.explain(np.zeros(4, np.float32))
    assert explanation.random and explanation.chosen is None and explanation.evidence == ()
    assert "no index yet" in str(explanation) and explanation.to_dict()["chosen"] is None
    assert model.action_space.contains(explanation.action.astype(np.float32))
    with pytest.raises(ValueError, match="no index"):
        fidelity(model, ENV_ID, n_steps=10)
    with pytest.raises(ValueError, match="no index"):
        write_report(model, ENV_ID, "unused.html")


def test_bad_input_gets_a_clear_error(saved_agent):
    model, _ = saved_agent
    with pytest.raises(ValueError, match="does not fit the observation space"):
        model.explain(np.zeros(5, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        model.explain(np.full(4, np.nan, np.float32))
    with pytest.raises(ValueError, match="obs, info"):
        model.explain((np.zeros(4, np.float32), {}))
    with pytest.raises(ValueError, match="one entry per live row"):
        model.forget(np.ones(3, dtype=bool))
    with pytest.raises(ValueError, match="integer keys"):
        model.forget([0.5])
    with pytest.raises(KeyError, match="not in memory"):
        model.forget([10**9])
    with pytest.raises(TypeError, match="fidelity takes"):
        fidelity(model, 42)


def test_forget_changes_the_decision(saved_agent):
    model, path = saved_agent
    model = ANQ.load(path)
    obs = _observations(model, 50, seed=5)
    before = model.explain(obs)
    n_rows = len(model.memory)
    forgotten = model.forget([before[0].chosen.key])
    np.testing.assert_array_equal(forgotten, [before[0].chosen.key])
    assert len(model.memory) == n_rows - 1
    after = model.explain(obs[0])
    assert before[0].chosen.key not in [e.key for e in after.evidence]
    assert after.chosen.key != before[0].chosen.key
    np.testing.assert_array_equal(after.action, model.predict(obs[0], deterministic=True)[0])

    # a mask over the live rows: forget a whole episode, and nothing of it is evidence any more
    live = model.memory.live_keys()
    episode = model.memory.get(before[1].chosen.key)["episode_id"]
    mask = model.memory.get(live)["episode_id"] == episode
    dropped = model.forget(mask)
    np.testing.assert_array_equal(dropped, live[mask])
    assert not model.memory.contains(dropped).any()
    for explanation in model.explain(obs):
        assert all(e.episode_id != episode for e in explanation.evidence)
    predicted, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(np.stack([e.action for e in model.explain(obs)]), predicted)


def test_sim_state_is_optional_and_follows_vec_normalize():
    off = ANQ("MlpPolicy", ENV_ID, store_sim_state=False, seed=0, **SMALL)
    assert off.memory.sim_state_dim == 0
    assert ANQ("MlpPolicy", "Pendulum-v1", seed=0, **SMALL).memory.sim_state_dim == 0  # not MuJoCo: auto off
    with pytest.raises(ValueError, match="store_sim_state=True needs MuJoCo"):
        ANQ("MlpPolicy", "Pendulum-v1", store_sim_state=True, **SMALL)
    # VecNormalize around two envs: the states are those of the raw (stored) observations
    env = VecNormalize(make_vec_env(ENV_ID, n_envs=2, seed=0))
    model = ANQ("MlpPolicy", env, seed=0, **SMALL)
    assert model.memory.sim_state_dim == 4
    model.learn(1_200)  # 600 steps per env: one learning phase
    assert model.memory.is_indexed
    rows = model.memory.get(model.memory.live_keys())
    np.testing.assert_allclose(rows["sim_state"], rows["observation"], atol=1e-6)
    assert set(rows["env_index"].tolist()) == {0, 1}
    explanation = model.explain(env.normalize_obs(rows["observation"][:1]))[0]
    assert explanation.chosen.sim_state is not None


def _images(html_text):
    sources = re.findall(r'(?:src|href)="([^"]*)"', html_text)
    assert sources, "the report has no images"
    images = {}
    for source in sources:
        assert source.startswith("data:image/png;base64,"), f"the report references an outside file: {source[:60]}"
        images.setdefault(source, Image.open(io.BytesIO(base64.b64decode(source.split(",", 1)[1]))))
    return sources, images


def _need_offscreen_rendering():
    """Skip where MuJoCo cannot render offscreen (no EGL); in CI (SB3_ANQ_CI=1) fail instead."""
    from sb3_anq.explain.render import close_render_env, make_render_env

    try:
        env = make_render_env(ENV_ID, 32, 32)
        env.reset(seed=0)
        env.render()
        close_render_env(env)  # a GL context left to the garbage collector blanks the next one
    except Exception as error:  # noqa: BLE001 - whatever the GL stack raises
        message = f"offscreen MuJoCo rendering (MUJOCO_GL={os.environ.get('MUJOCO_GL')}) fails: {error}. Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0"
        if os.environ.get("SB3_ANQ_CI"):
            pytest.fail(message)
        pytest.skip(message)


def test_report_renders_the_retrieved_states(saved_agent, tmp_path):
    _need_offscreen_rendering()
    model, _ = saved_agent
    summary = write_report(model, ENV_ID, tmp_path / "report.html", n_samples=3, top=2, json_path=tmp_path / "steps.json")
    text = summary.path.read_text()
    assert len(summary.sampled_steps) == 3 and summary.episode_length >= 3
    assert summary.n_frames >= 3 * 3  # now + the 2 most similar (+ the chosen one) per step
    frames = re.findall(r'<figure class="(now|chosen|other)"><img alt="\w+" src="([^"]+)"', text)
    assert len(frames) == summary.n_frames
    _, images = _images(text)
    for _, source in frames:
        pixels = np.asarray(images[source].convert("RGB"), dtype=np.float32)
        assert pixels.shape == (240, 240, 3) and pixels.var() > 0  # a real render, not a blank frame
    assert sum(kind == "chosen" for kind, _ in frames) == 3
    assert "similarity" in text and "because in" in text and "The evidence over the episode" in text
    steps = json.loads((tmp_path / "steps.json").read_text())
    assert len(steps) == summary.episode_length and steps[0]["chosen"] is not None


def test_cli_finds_the_latest_zoo_run_and_vec_normalize(saved_agent, tmp_path, capsys):
    _need_offscreen_rendering()  # the last report renders
    model, path = saved_agent
    for run in (1, 3):  # the zoo's layout: logs/anq/{env}_{N}/{env}.zip
        (tmp_path / "logs" / "anq" / f"{ENV_ID}_{run}").mkdir(parents=True)
    latest = tmp_path / "logs" / "anq" / f"{ENV_ID}_3"
    model.save(latest / f"{ENV_ID}.zip")
    stats = VecNormalize(make_vec_env(ENV_ID, n_envs=1), norm_obs=False)  # identity statistics
    (latest / ENV_ID).mkdir()
    stats.save(str(latest / ENV_ID / "vecnormalize.pkl"))
    from rl_zoo3.utils import get_latest_run_id

    assert get_latest_run_id(str(tmp_path / "logs" / "anq"), ENV_ID) == 3
    out = main(["--algo", "anq", "--env", ENV_ID, "-f", str(tmp_path / "logs"), "--n-samples", "2", "--top", "1", "--no-render"])
    assert out == latest / f"explain_{ENV_ID}.html"
    printed = capsys.readouterr()
    assert "vecnormalize.pkl" in printed.err and "Wrote" in printed.out
    text = out.read_text()
    _images(text)
    assert text.count('<img class="obs" alt="observation vector (now)"') == 2 and "no frame" not in text  # --no-render: plots on the cards
    assert "VecNormalize</th><td>yes" in text
    with pytest.raises(SystemExit, match="best_model.zip"):
        main(["--env", ENV_ID, "-f", str(tmp_path / "logs"), "--load-best"])
    direct = main(["--model", str(path), "--env", ENV_ID, "-o", str(tmp_path / "direct.html"), "--n-samples", "1", "--top", "1"])
    assert direct.exists()


def test_explain_function_matches_method(saved_agent):
    model, _ = saved_agent
    obs = _observations(model, 20, seed=6)
    assert [e.chosen.key for e in explain(model.policy, obs)] == [e.chosen.key for e in model.explain(obs)]


def test_report_chart_legends_cover_no_bar(saved_agent, tmp_path, monkeypatch):
    """Every legend of the report's charts sits where no bar is (outside the axes), and inside the saved image."""
    from matplotlib.patches import Rectangle

    from sb3_anq.explain import report

    figures = []
    original = report._figure_png

    def keep(figure, *args, **kwargs):
        figures.append(figure)
        return original(figure, *args, **kwargs)

    monkeypatch.setattr(report, "_figure_png", keep)
    model, _ = saved_agent
    write_report(model, ENV_ID, tmp_path / "report.html", n_samples=3, top=4, render=False)
    legends = 0
    for figure in figures:
        figure.canvas.draw()
        renderer = figure.canvas.get_renderer()
        saved = figure.get_tightbbox(renderer).transformed(figure.dpi_scale_trans)  # what bbox_inches="tight" keeps, px
        bars = [patch.get_window_extent(renderer) for ax in figure.axes for patch in ax.patches
                if isinstance(patch, Rectangle) and patch.get_height() != 0]
        for legend in [ax.get_legend() for ax in figure.axes if ax.get_legend()] + list(figure.legends):
            legends += 1
            box = legend.get_window_extent(renderer)
            covered = [bar for bar in bars if bar.overlaps(box)]
            assert not covered, f"a legend at {box} covers {len(covered)} bars"
            assert saved.x0 <= box.x0 and box.x1 <= saved.x1 and saved.y0 <= box.y0 and box.y1 <= saved.y1
    assert legends >= 3  # one per step at least: the actions chart


def _page_data(text):
    """The data the interactive viewer embeds (its numbers rounded to 7 significant digits)."""
    return json.loads(re.search(r'<script id="anq-data" type="application/json">(.*?)</script>', text, flags=re.S).group(1))


def test_viewer_forget_is_model_forget_then_explain(saved_agent, tmp_path):
    """
    The viewer's "what if this row were forgotten" is what ``model.forget([key])`` then
    ``model.explain(obs)`` give on a fresh copy of the model, bit for bit; the model itself is untouched.
    """
    from conftest import assert_same_model

    from sb3_anq.explain.episode import run_episode
    from sb3_anq.explain.viewer import forget_each

    model, path = saved_agent
    out = main(["--model", str(path), "--env", ENV_ID, "--interactive", "--no-render", "--max-steps", "30",
                "--forget-rows", "2", "-o", str(tmp_path / "why.html")])
    text = out.read_text()
    assert "http" not in text and "<link" not in text  # one file: nothing fetched
    data = _page_data(text)
    episode = run_episode(model, ENV_ID, max_steps=30, seed=0)
    length = len(episode.explanations)
    assert len(data["steps"]) == length and data["forgetRows"] == 2 and data["forgetSteps"] == length
    steps = sorted({0, length // 2, length - 1})
    answers, n_forgets = forget_each(model.policy, episode.explanations, steps, 2)
    assert_same_model(model, ANQ.load(path))  # the viewer and forget_each worked on copies
    assert n_forgets >= 2 and sum(len(a) for a in answers.values()) == 2 * len(steps)
    changed = 0
    for step in steps:
        explanation = episode.explanations[step]
        # the chosen row, and the most similar other one
        most_similar = next(row.key for row in explanation.evidence if row.rank != explanation.chosen_rank)
        assert set(answers[step]) == {explanation.chosen.key, most_similar}
        for key, answer in answers[step].items():
            fresh = ANQ.load(path)
            fresh.forget([key])
            why = fresh.explain(explanation.observation)
            assert answer["chosen"] == why.chosen.key and answer["evidence"] == [row.key for row in why.evidence]
            np.testing.assert_array_equal(answer["action"], why.action)
            assert answer["q"] == why.chosen.q and answer["same"] == np.array_equal(why.action, explanation.action)
            shown = data["steps"][step]["forget"][str(key)]  # the page says the same
            assert shown["chosen"] == answer["chosen"] and shown["same"] == answer["same"]
            np.testing.assert_allclose(shown["action"], answer["action"], rtol=1e-4, atol=1e-6)
            changed += not answer["same"]
    assert changed >= 1  # forgetting the chosen row hands the choice to another row
    sparse = _page_data(main(["--model", str(path), "--env", ENV_ID, "--interactive", "--no-render", "--max-steps", "30",
                               "--forget-steps", "4", "-o", str(tmp_path / "sparse.html")]).read_text())
    covered = [i for i, step in enumerate(sparse["steps"]) if step["forget"]]
    assert sparse["forgetSteps"] == len(covered) == 4 and covered[0] == 0 and covered[-1] == length - 1
    assert all(len(step["forget"]) == 1 for step in sparse["steps"] if step["forget"])


def test_renderers_one_after_another_render_frames():
    """Each renderer frees its GL objects in its own context: the next one in the process still draws (it drew black)."""
    _need_offscreen_rendering()
    from sb3_anq.explain.render import StateRenderer

    for shadows in (True, False, True):
        renderer = StateRenderer(ENV_ID, 48, 48, shadows=shadows)
        state = np.concatenate((renderer.unwrapped.data.qpos, renderer.unwrapped.data.qvel))
        frames = [renderer.render(state) for _ in range(2)]
        renderer.close()
        assert all(frame.std() > 5 for frame in frames), f"a black frame (shadows={shadows})"


def test_observation_plots_name_their_dimensions():
    """The bars of the observation plots are named where gymnasium's docs say, else obs[i] (issue 36)."""
    from sb3_anq.explain.wording import observation_legend, observation_names

    assert observation_names("Pendulum-v1", 3) == ["cos(theta)", "sin(theta)", "angular velocity"]
    assert observation_names("InvertedPendulum-v4", 4)[1] == "pole angle" and len(observation_names("Hopper-v4", 11)) == 11
    assert observation_names("Hopper-v4", 12) == [f"obs[{i}]" for i in range(12)]  # other env kwargs: other dimensions
    assert observation_names("MyEnv-v0", 2) == ["obs[0]", "obs[1]"]
    assert observation_legend("Pendulum-v1", 3) == "the bars are 0 cos(theta), 1 sin(theta), 2 angular velocity"
    assert observation_legend("MyEnv-v0", 5) == "the bars are obs[0] to obs[4], left to right"


def test_viewer_says_rows_shown_and_the_memorys_size_and_caps_what_if(saved_agent, tmp_path):
    """
    The viewer's summary and facts give the rows shown and the rows in memory apart; "what if
    forgotten" covers every step by default where forget is cheap, and a budget caps it.
    """
    from sb3_anq.explain.viewer import write_viewer

    model, _ = saved_agent
    summary = write_viewer(model, ENV_ID, tmp_path / "why.html", max_steps=20, render=False)
    assert summary.memory_rows == len(model.memory) > summary.n_rows > 0
    assert summary.forget_steps == summary.episode_length  # a small memory: every step
    text = summary.path.read_text()
    assert f"<th>rows in memory</th><td>{len(model.memory)}</td>" in text and f"<th>rows shown in this page</th><td>{summary.n_rows}</td>" in text
    assert f"<th>rows used per choice</th><td>{model.n_neighbors} (retrieved by similarity)</td>" in text
    capped = write_viewer(model, ENV_ID, tmp_path / "capped.html", max_steps=20, render=False, forget_budget_s=1e-9)
    assert capped.forget_steps == 1
    data = _page_data(capped.path.read_text())
    assert sum(bool(step["forget"]) for step in data["steps"]) == 1 and data["memoryRows"] == len(model.memory)
    step = data["steps"][0]
    assert step["rule"] == "q" and step["weights"].count(1.0) == 1 and step["weightedSum"] is None

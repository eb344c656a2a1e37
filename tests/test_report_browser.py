"""
The explanation report as a user sees it: opened in a real headless browser (Chromium, driven by
Selenium) at 1280 and 1920 px, its layout measured in the DOM.

Needs Debian's `chromium` and `chromium-driver` and `selenium` (the `test` extra). Where they are
missing the tests are skipped, except in CI (`SB3_ANQ_CI=1`, set by .ci/run, which installs them),
where a skip would hide a gap. Screenshots land in the test's tmp_path, or in
``$SB3_ANQ_SCREENSHOTS`` when that is set (to look at them).
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from sb3_anq import ANQ
from sb3_anq.explain import write_report

IN_CI = os.environ.get("SB3_ANQ_CI") == "1"
WIDTHS = (1280, 1920)
SMALL = dict(buffer_size=5_000, train_freq=500, gradient_steps=5, batch_size=64,
             policy_kwargs=dict(net_arch=[32, 32, 32], embedding_dim=16))
# Chromium as root in a container: no sandbox, no GPU, nothing that reaches out to the network.
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-first-run", "--hide-scrollbars")


def skip_or_fail(reason: str) -> None:
    if IN_CI:
        pytest.fail(f"{reason} (CI installs it: see .ci/run)")
    pytest.skip(reason)


def _browser_binaries() -> tuple[str, str]:
    try:
        import selenium  # noqa: F401
    except ImportError:
        skip_or_fail("selenium is not installed (pip install -e '.[test]')")
    browser = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
    driver = shutil.which("chromedriver")
    if browser is None or driver is None:
        skip_or_fail("no headless Chromium: needs chromium and chromedriver on PATH (Debian: apt-get install chromium chromium-driver)")
    return browser, driver  # type: ignore[return-value]


@pytest.fixture(scope="module")
def browser():
    """Opens a page at a window width and returns the driver; one Chromium for the module."""
    browser_path, driver_path = _browser_binaries()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = browser_path
    profile = tempfile.mkdtemp(prefix="sb3-anq-chromium-")
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={WIDTHS[0]},1000"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    try:
        driver = webdriver.Chrome(service=Service(driver_path), options=options)
    except Exception as error:  # noqa: BLE001 - whatever a broken browser install raises
        skip_or_fail(f"headless Chromium ({browser_path}, {driver_path}) does not start: {error}")
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def _need_offscreen_rendering() -> None:
    from sb3_anq.explain.render import close_render_env, make_render_env

    try:
        env = make_render_env("InvertedPendulum-v4", 32, 32)
        env.reset(seed=0)
        env.render()
        close_render_env(env)  # a GL context left to the garbage collector blanks the next one
    except Exception as error:  # noqa: BLE001 - whatever the GL stack raises
        skip_or_fail(f"offscreen MuJoCo rendering (MUJOCO_GL={os.environ.get('MUJOCO_GL')}) fails: {error}. "
                     "Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Tiny agents, trained once per env and saved: Pendulum-v1 (no simulator state to render), InvertedPendulum-v4 (rendered)."""
    folder = tmp_path_factory.mktemp("models")
    trained: dict[str, tuple[ANQ, pathlib.Path]] = {}

    def model(env_id: str) -> tuple[ANQ, pathlib.Path]:
        if env_id not in trained:
            if env_id == "InvertedPendulum-v4":
                _need_offscreen_rendering()
            agent = ANQ("MlpPolicy", env_id, seed=0, **SMALL)
            agent.learn(1_500)
            agent.save(folder / f"{env_id}.zip")
            trained[env_id] = agent, folder / f"{env_id}.zip"
        return trained[env_id]

    return model


@pytest.fixture(scope="module")
def reports(models, tmp_path_factory):
    """Static reports of the tiny agents, made once per env."""
    folder = tmp_path_factory.mktemp("reports")
    paths: dict[str, pathlib.Path] = {}

    def report(env_id: str) -> pathlib.Path:
        if env_id not in paths:
            model, _ = models(env_id)
            # top=4: with the current state and a chosen row outside the top 4, six cards per step
            paths[env_id] = write_report(model, env_id, folder / f"{env_id}.html", n_samples=3, top=4, max_steps=200).path
        return paths[env_id]

    return report


#: Per step section: its cards (kind, box, whether the picture loaded) and the chart images.
LAYOUT_JS = """
const box = e => { const r = e.getBoundingClientRect(); return {left: r.left, right: r.right, top: r.top, bottom: r.bottom}; };
return {
  viewport: window.innerWidth,
  pageWidth: document.documentElement.scrollWidth,
  sections: [...document.querySelectorAll('section')].map(section => {
    const cards = section.querySelector('.cards');
    return {
      title: section.querySelector('h2').textContent,
      container: cards ? {box: box(cards), scrollWidth: cards.scrollWidth, clientWidth: cards.clientWidth} : null,
      cards: [...section.querySelectorAll('.cards > figure')].map(f => {
        const img = f.querySelector('img');
        return {kind: f.className, box: box(f), caption: f.querySelector('figcaption').textContent,
                img: img ? {loaded: img.complete && img.naturalWidth > 0, box: box(img), naturalWidth: img.naturalWidth} : null};
      }),
      empty: section.querySelectorAll('.noimage').length,
    };
  }),
  images: [...document.images].map(i => ({alt: i.alt, loaded: i.complete && i.naturalWidth > 0,
                                         shown: i.getBoundingClientRect().width, natural: i.naturalWidth})),
};
"""


def _open(driver, path: pathlib.Path, width: int, shots: pathlib.Path) -> dict:
    driver.set_window_size(width, 1000)
    driver.get(path.as_uri())
    height = driver.execute_script("return document.documentElement.scrollHeight")
    driver.set_window_size(width, min(height + 120, 8000))  # the whole page in one screenshot
    layout = driver.execute_script(LAYOUT_JS)
    shots.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(shots / f"{path.stem}_{width}.png"))
    layout["console"] = [entry for entry in driver.get_log("browser") if entry["level"] in ("SEVERE", "WARNING")]
    return layout


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v4"])
def test_report_layout_in_chromium(browser, reports, env_id, tmp_path):
    shots = pathlib.Path(os.environ.get("SB3_ANQ_SCREENSHOTS") or tmp_path)
    for width in WIDTHS:
        layout = _open(browser, reports(env_id), width, shots)
        where = f"{env_id} at {width} px"
        assert layout["console"] == [], f"{where}: browser console: {layout['console']}"
        assert layout["pageWidth"] <= layout["viewport"], f"{where}: the page scrolls sideways"
        assert all(image["loaded"] for image in layout["images"]), f"{where}: an image did not load"
        for image in layout["images"]:  # charts are shown at their own size or smaller, never cropped
            assert image["shown"] <= image["natural"] + 1, f"{where}: {image['alt']} is stretched"
        steps = [s for s in layout["sections"] if s["title"].startswith("Step")]
        assert len(steps) == 3
        for section in steps:
            cards, name = section["cards"], f"{where}, {section['title']}"
            kinds = [card["kind"] for card in cards]
            assert kinds.count("now") == 1 and kinds.count("chosen") == 1 and len(cards) >= 5, f"{name}: {kinds}"
            tops = {round(card["box"]["top"]) for card in cards}
            assert len(tops) == 1, f"{name}: the cards wrap onto {len(tops)} rows: {[(c['kind'], c['box']['top']) for c in cards]}"
            # the current state, then the chosen row, then the other neighbours
            assert kinds[:2] == ["now", "chosen"], f"{name}: {kinds}"
            container = section["container"]
            assert container["scrollWidth"] <= container["clientWidth"] + 1, f"{name}: cards hidden to the right"
            for card in cards:  # every card inside the page, with a picture (a frame or an observation plot)
                assert card["box"]["right"] <= container["box"]["right"] + 1, f"{name}: {card['kind']} card cut off"
                assert card["img"] is not None and card["img"]["loaded"], f"{name}: {card['kind']} card has no picture"
                assert card["img"]["box"]["right"] <= card["box"]["right"] + 1, f"{name}: picture wider than its card"
            assert section["empty"] == 0, f"{name}: an empty 'no frame' box"
            assert "now (step" in cards[0]["caption"] and "chosen" in cards[1]["caption"]


# ---------------------------------------------------------------------- the interactive viewer (issue 20)
#: What the viewer shows: the step under the cursor, its cards, the neighbour table, "what if", the context.
VIEWER_JS = """
const card = f => ({kind: f.classList.contains('now') ? 'now' : f.classList.contains('chosen') ? 'chosen' : 'other',
                    key: f.dataset.key === undefined ? null : Number(f.dataset.key), caption: f.querySelector('figcaption').innerText,
                    picture: f.querySelector('.picture').tagName.toLowerCase(), forget: !!f.querySelector('input.forget-toggle'),
                    forgotten: f.classList.contains('forgotten')});
const whatif = document.getElementById('whatif'), context = document.getElementById('context');
return {
  viewport: window.innerWidth, pageWidth: document.documentElement.scrollWidth,
  label: document.getElementById('step-label').textContent, slider: document.getElementById('slider').value,
  cards: [...document.querySelectorAll('#cards > figure')].map(card),
  cardTops: [...document.querySelectorAll('#cards > figure')].map(f => Math.round(f.getBoundingClientRect().top)),
  table: [...document.querySelectorAll('#neighbours tr.neighbour')].map(r => Number(r.dataset.key)),
  whatif: {cls: whatif.className, key: whatif.dataset.key, chosen: whatif.dataset.chosen, action: whatif.dataset.action, text: whatif.innerText,
           card: whatif.querySelector('figure') ? whatif.querySelector('figure').innerText : null},
  context: {hidden: context.hidden, key: context.dataset.key, cards: [...document.querySelectorAll('#context-cards > figure')].map(card)},
};
"""


def _number(caption: str, label: str) -> float:
    import re

    match = re.search(rf"{label} (-?\d+\.\d+)", caption)
    assert match, f"no {label!r} in {caption!r}"
    return float(match.group(1))


def _not_blank(element, what: str, colours: int) -> None:
    """A screenshot of the element: more than ``colours`` colours and contrast (a rendered frame: many; a plot: a few)."""
    import io

    import numpy as np
    from PIL import Image

    pixels = np.asarray(Image.open(io.BytesIO(element.screenshot_as_png)).convert("RGB"), dtype=np.float32)
    assert pixels.size and pixels.std() > 10 and len(np.unique(pixels.reshape(-1, 3), axis=0)) > colours, f"{what} looks blank"


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v4"])
def test_viewer_in_chromium(browser, models, env_id, tmp_path):
    """
    The interactive viewer, used as a person would: the slider dragged and moved with the arrow keys,
    a neighbour clicked, "what if forgotten" ticked. What it shows is checked against
    ``model.explain`` and against ``model.forget([key])`` + ``explain`` on a fresh copy of the model;
    its pictures are not blank; its console has no errors.
    """
    import numpy as np
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    from sb3_anq.explain.episode import run_episode
    from sb3_anq.explain.viewer import write_viewer

    model, saved = models(env_id)
    context = 4
    summary = write_viewer(model, env_id, tmp_path / "why.html", max_steps=40, top=3, forget_rows=2, context=context)
    episode = run_episode(model, env_id, max_steps=40, seed=0)
    length = len(episode.explanations)
    assert summary.episode_length == length >= 4 and summary.forget_steps == length
    assert (summary.n_frames > 0) == (env_id == "InvertedPendulum-v4")
    shots = pathlib.Path(os.environ.get("SB3_ANQ_SCREENSHOTS") or tmp_path)
    shots.mkdir(parents=True, exist_ok=True)
    browser.set_window_size(1280, 1400)
    browser.get(summary.path.as_uri())
    view = lambda: browser.execute_script(VIEWER_JS)  # noqa: E731

    # 1. Drag the slider to a step (its value, then the input event a drag fires), then the arrow keys:
    # on the focused slider (the browser moves it), and on the page (the viewer's own keys).
    step = length // 2
    slider = browser.find_element(By.ID, "slider")
    browser.execute_script("arguments[0].value = arguments[1]; arguments[0].dispatchEvent(new Event('input'));", slider, step - 2)
    slider.send_keys(Keys.ARROW_RIGHT)
    assert view()["label"] == f"step {step - 1} of {length - 1}"
    browser.find_element(By.TAG_NAME, "h1").click()  # the focus off the slider
    ActionChains(browser).send_keys(Keys.ARROW_RIGHT).perform()
    shown = view()
    assert shown["label"] == f"step {step} of {length - 1}" and shown["slider"] == str(step)

    # 2. The cards and the table against the model's own explanation of that step's observation.
    observation = episode.explanations[step].observation
    why = model.explain(observation)
    ranks = [why.chosen_rank] + [rank for rank in range(3) if rank != why.chosen_rank]
    assert [c["kind"] for c in shown["cards"]] == ["now", "chosen"] + ["other"] * (len(ranks) - 1)
    assert [c["key"] for c in shown["cards"][1:]] == [why.evidence[rank].key for rank in ranks]
    assert shown["table"] == [row.key for row in why.evidence]
    assert len(set(shown["cardTops"])) == 1 and shown["pageWidth"] <= shown["viewport"], "cards wrap or the page scrolls sideways"
    action_of = lambda caption: [float(x) for x in caption.split("action [")[1].split("]")[0].split(",")]  # noqa: E731
    np.testing.assert_allclose(action_of(shown["cards"][0]["caption"]), why.action, atol=0.006)
    np.testing.assert_allclose(action_of(shown["cards"][1]["caption"]), why.action, atol=0.006)  # the chosen row's action
    for card, rank in zip(shown["cards"][1:], ranks):
        row = why.evidence[rank]
        np.testing.assert_allclose(action_of(card["caption"]), row.action, atol=0.006)
        assert abs(_number(card["caption"], "q") - row.q) < 1.5e-3 and abs(_number(card["caption"], "similarity") - row.similarity) < 1.5e-4
        assert f"episode {row.episode_id}, step {row.episode_step}" in card["caption"] and f"key {row.key}" in card["caption"]
    picture = "img" if env_id == "InvertedPendulum-v4" else "canvas"  # frames, or observation plots where nothing renders
    colours = 64 if picture == "img" else 3
    assert all(c["picture"] == picture for c in shown["cards"]), [c["picture"] for c in shown["cards"]]
    for selector in ("#cards figure.now .picture", "#cards figure.chosen .picture"):
        _not_blank(browser.find_element(By.CSS_SELECTOR, selector), f"{env_id}: {selector}", colours)

    # 3. Click the chosen neighbour: its own stored episode around it, as the memory holds it.
    chosen = why.chosen
    browser.find_element(By.CSS_SELECTOR, "#cards figure.chosen figcaption").click()
    shown = view()
    rows = model.memory.get(model.memory.live_keys())
    near = (rows["episode_id"] == chosen.episode_id) & (np.abs(rows["episode_step"] - chosen.episode_step) <= context)
    order = np.argsort(rows["episode_step"][near], kind="stable")
    assert not shown["context"]["hidden"] and shown["context"]["key"] == str(chosen.key)
    assert [c["key"] for c in shown["context"]["cards"]] == rows["key"][near][order].tolist()
    for card, q in zip(shown["context"]["cards"], rows["q"][near][order]):
        assert abs(_number(card["caption"], "q") - q) < 1.5e-3
    _not_blank(browser.find_element(By.CSS_SELECTOR, "#context-cards figure.centre .picture"), f"{env_id}: the clicked row in its episode", colours)
    # a row of the table (no card): its episode too
    other = next(row for row in why.evidence if row.key not in {c["key"] for c in shown["cards"]})
    browser.find_element(By.CSS_SELECTOR, f'#neighbours tr[data-key="{other.key}"]').click()
    near = (rows["episode_id"] == other.episode_id) & (np.abs(rows["episode_step"] - other.episode_step) <= context)
    assert [c["key"] for c in view()["context"]["cards"]] == rows["key"][near][np.argsort(rows["episode_step"][near], kind="stable")].tolist()

    # 4. Tick "what if forgotten" on each covered card: the answer of forget + explain on a fresh copy.
    toggles = browser.find_elements(By.CSS_SELECTOR, "#cards input.forget-toggle")
    assert len(toggles) == 2  # the chosen row and the most similar other one
    for toggle in toggles:
        key = int(toggle.get_attribute("data-key"))
        toggle.click()
        shown = view()
        fresh = ANQ.load(saved)
        fresh.forget([key])
        without = fresh.explain(observation)
        assert shown["whatif"]["key"] == str(key) and shown["whatif"]["chosen"] == str(without.chosen.key)
        np.testing.assert_allclose(json.loads(shown["whatif"]["action"]), without.action, rtol=1e-4, atol=1e-6)
        same = bool(np.array_equal(without.action, why.action))
        assert shown["whatif"]["cls"] == ("same" if same else "changed") and f"Without row {key}" in shown["whatif"]["text"]
        assert [c["key"] for c in shown["cards"] if c["forgotten"]] == [key]
        assert f"key {without.chosen.key}" in shown["whatif"]["card"]  # the row that would decide, its action the answer's
        np.testing.assert_allclose(action_of(shown["whatif"]["card"]), without.action, atol=0.006)
        if key == chosen.key:
            assert not same, "forgetting the chosen row leaves the action as it was"
            assert "difference" in shown["whatif"]["text"]
            browser.save_screenshot(str(shots / f"viewer_{env_id}_forget.png"))
        toggle.click()  # untick: nothing forgotten
        assert view()["whatif"]["key"] is None and not any(c["forgotten"] for c in view()["cards"])
    assert ANQ.load(saved).explain(observation).chosen.key == model.explain(observation).chosen.key == chosen.key  # the model untouched

    console = [entry for entry in browser.get_log("browser") if entry["level"] in ("SEVERE", "WARNING")]
    assert console == [], f"{env_id}: browser console: {console}"


# ---------------------------------------------------------------------- how the action was formed (issue 36)
ELITE = dict(SMALL, policy_kwargs=dict(SMALL["policy_kwargs"], acting_rule="elite",
                                       acting_rule_kwargs=dict(elite_episodes=3, elite_neighbors=8)))


@pytest.fixture(scope="module")
def elite_model():
    """A tiny Pendulum-v1 agent acting by the elite regression (15 finished episodes, the 3 best the elite)."""
    agent = ANQ("MlpPolicy", "Pendulum-v1", seed=0, **ELITE)
    agent.learn(3_000)
    assert agent.policy.acting_rule.elite is not None
    return agent


#: Per step (a section of the report, or the viewer's step): the printed weights, stored actions (in the env's
#: bounds, and scaled to [-1, 1] where the rule combines rows), sum, correction, clipped sum and action.
PRINTED_JS = """
const numbers = text => [...text.matchAll(/-?\\d+\\.\\d+/g)].map(m => Number(m[0]));
return [...document.querySelectorAll(arguments[0])].map(root => {
  const one = selector => { const e = root.querySelector(selector); return e ? numbers(e.innerText) : null; };
  const cell = (tr, selector) => { const e = tr.querySelector(selector); return e ? numbers(e.innerText) : null; };
  return {
    rows: [...root.querySelectorAll('tr.row, tr.neighbour')].map(tr => ({key: Number(tr.dataset.key), chosen: tr.classList.contains('chosen'),
      weight: numbers(tr.querySelector('td.weight').innerText)[0], action: cell(tr, 'td.stored-action'), scaled: cell(tr, 'td.stored-scaled')})),
    sum: one('.weighted-sum'), correction: one('.correction'), scaledAction: one('.scaled-action'), action: one('.action'),
    cards: [...root.querySelectorAll('figure')].map(f => ({kind: f.className, caption: f.querySelector('figcaption').innerText})),
    words: root.innerText,
  };
});
"""


def _assert_printed_numbers_make_the_action(step: dict, low, high, where: str) -> None:
    """
    The action printed, recomputed from the printed numbers alone: ``unscale(clip(sum_j w_j a_j [+ correction], -1, 1))``
    over the scaled stored actions (the rule's units) within the rounding of what is printed (4
    decimals: each weight and action off by up to 5e-5).
    """
    import numpy as np

    half = 5e-5
    weights = np.array([row["weight"] for row in step["rows"]])
    action = np.array(step["action"])
    if step["sum"] is None:  # one row's own action: weight 1 on the chosen row, 0 on every other
        assert sorted(weights.tolist()) == [0.0] * (len(weights) - 1) + [1.0], f"{where}: weights {weights}"
        chosen = [row for row in step["rows"] if row["chosen"]]
        assert len(chosen) == 1 and weights[[row["chosen"] for row in step["rows"]]][0] == 1.0, where
        np.testing.assert_allclose(chosen[0]["action"], action, atol=1e-12, err_msg=f"{where}: the chosen row's action is the action")
        return
    scaled = np.array([row["scaled"] for row in step["rows"]])
    bound = (np.abs(weights)[:, None] * half + np.abs(scaled) * half + half * half).sum(axis=0) + half
    recomputed = (weights[:, None] * scaled).sum(axis=0)
    assert np.all(np.abs(recomputed - np.array(step["sum"])) <= bound), f"{where}: sum {recomputed} vs printed {step['sum']} (bound {bound})"
    if step["correction"] is not None:
        recomputed, bound = recomputed + np.array(step["correction"]), bound + half
    clipped = np.clip(recomputed, -1.0, 1.0)
    assert np.all(np.abs(clipped - np.array(step["scaledAction"])) <= bound + half), f"{where}: clip(sum) {clipped} vs {step['scaledAction']}"
    unscaled = low + 0.5 * (clipped + 1.0) * (high - low)
    bound_env = (bound + half) * 0.5 * (high - low) + half
    assert np.all(np.abs(unscaled - action) <= bound_env), f"{where}: unscale(clip(sum)) {unscaled} vs printed action {action}"
    assert np.all(bound_env < 2e-3), f"{where}: the printed numbers leave {bound_env} of doubt"


def test_report_numbers_recompute_the_action(browser, elite_model, models, tmp_path):
    """
    The static report, for the elite regression and for the paper's rule: the weights and stored
    actions printed in each step's table recompute the printed action; the cards and the words say
    how it was formed; the facts give the rows the rule used.
    """
    import numpy as np

    from sb3_anq.explain.episode import run_episode

    for name, model in (("elite regression", elite_model), ("q", models("Pendulum-v1")[0])):
        path = write_report(model, "Pendulum-v1", tmp_path / f"{name}.html", n_samples=3, top=3, max_steps=200).path
        browser.set_window_size(1280, 1000)
        browser.get(path.as_uri())
        steps = browser.execute_script(PRINTED_JS, "section")
        steps = [s for s in steps if s["rows"]]
        assert len(steps) == 3, name
        episode = run_episode(model, "Pendulum-v1", max_steps=200)
        low, high = model.action_space.low, model.action_space.high
        for step, index in zip(steps, (0, 100, 199)):
            where = f"{name}, step {index}"
            why = episode.explanations[index]
            assert why.rule == name and len(step["rows"]) == why.n_neighbors == (8 if name != "q" else model.n_neighbors)
            _assert_printed_numbers_make_the_action(step, low, high, where)
            np.testing.assert_allclose(step["action"], why.action, atol=5e-5 + 1e-6, err_msg=where)
            chosen = step["cards"][1]["caption"]
            if name == "elite regression":
                assert "largest weight" in chosen and "not the action taken" in chosen and "distance" in chosen, chosen
                assert "similarity" not in chosen and "weight" in step["cards"][2]["caption"]
                assert "weighted combination" in step["words"] and "Euclidean distance" in step["words"]
            else:
                assert " chosen" in chosen and "(the action taken)" in chosen and "similarity" in chosen
        facts = {row.find_element("tag name", "th").text: row.find_element("tag name", "td").text
                 for row in browser.find_elements("css selector", "body > table tr")}
        intro = browser.find_element("css selector", "body > p").text
        if name == "elite regression":
            assert facts["rows used per choice"].startswith("8 ") and "best episodes (the elite)" in facts
            assert "repeated" not in intro and "largest weight" in intro
        else:
            assert facts["rows used per choice"].startswith(f"{model.n_neighbors} ") and "repeated" in intro
        if name == "elite regression":
            shots = pathlib.Path(os.environ.get("SB3_ANQ_SCREENSHOTS") or tmp_path)
            shots.mkdir(parents=True, exist_ok=True)
            browser.find_elements("css selector", "section")[2].screenshot(str(shots / "report_elite_regression_step.png"))
    console = [entry for entry in browser.get_log("browser") if entry["level"] in ("SEVERE", "WARNING")]
    assert console == [], console


def test_viewer_numbers_recompute_the_action(browser, elite_model, models, tmp_path):
    """
    The viewer, for the elite regression and for the paper's rule, at several steps moved to with
    the slider: the printed weights and stored actions recompute the printed action; "what if
    forgotten" says how the new action is formed (under the regression: no "from row N").
    """
    import numpy as np
    from selenium.webdriver.common.by import By

    from sb3_anq.explain.episode import run_episode
    from sb3_anq.explain.viewer import write_viewer

    for name, model in (("elite regression", elite_model), ("q", models("Pendulum-v1")[0])):
        summary = write_viewer(model, "Pendulum-v1", tmp_path / f"{name}.html", max_steps=30, top=3, forget_rows=1)
        episode = run_episode(model, "Pendulum-v1", max_steps=30)
        assert summary.memory_rows == len(model.memory) and summary.n_rows <= summary.memory_rows
        browser.set_window_size(1280, 1400)
        browser.get(summary.path.as_uri())
        slider = browser.find_element(By.ID, "slider")
        low, high = model.action_space.low, model.action_space.high
        for index in (0, 7, 29):
            browser.execute_script("arguments[0].value = arguments[1]; arguments[0].dispatchEvent(new Event('input'));", slider, index)
            step = browser.execute_script(PRINTED_JS, "#step")[0]
            why = episode.explanations[index]
            where = f"viewer, {name}, step {index}"
            assert [row["key"] for row in step["rows"]] == [e.key for e in why.evidence], where
            _assert_printed_numbers_make_the_action(step, low, high, where)
            np.testing.assert_allclose(step["action"], why.action, atol=5e-5 + 1e-6, err_msg=where)
            chosen = next(card["caption"] for card in step["cards"] if "chosen" in card["kind"])
            browser.find_element(By.CSS_SELECTOR, "#cards figure.chosen input.forget-toggle").click()
            whatif = browser.find_element(By.ID, "whatif").text
            if name == "elite regression":
                assert "largest weight" in chosen and "not the action taken" in chosen and "distance" in chosen, chosen
                assert "weighted combination" in whatif and "from row" not in whatif, whatif
                assert "Euclidean distance" in browser.find_element(By.ID, "distance-note").text
            else:
                assert "(the action taken)" in chosen and "from row" in whatif, whatif
            assert "Observation plots: the bars are 0 cos(theta), 1 sin(theta), 2 angular velocity" in browser.find_element(By.ID, "obs-note").text
    console = [entry for entry in browser.get_log("browser") if entry["level"] in ("SEVERE", "WARNING")]
    assert console == [], console


def test_viewer_timeline_draws_a_point_at_every_computed_step(browser, models, tmp_path):
    """
    "What if forgotten" at a few isolated steps: the band "action change if the chosen row is
    forgotten" has a point at each of them, drawn (the canvas's pixel there is the band's colour).
    """
    from sb3_anq.explain.viewer import write_viewer

    model, _ = models("Pendulum-v1")
    summary = write_viewer(model, "Pendulum-v1", tmp_path / "sparse.html", max_steps=60, top=2, forget_rows=1, forget_steps=7)
    data = json.loads(summary.path.read_text().split('<script id="anq-data" type="application/json">')[1].split("</script>")[0])
    computed = [t for t, s in enumerate(data["steps"]) if not s["random"] and str(s["keys"][s["chosenRank"]]) in s["forget"]]
    assert len(computed) == 7 and all(b - a > 1 for a, b in zip(computed, computed[1:]))  # isolated: no two adjacent
    browser.set_window_size(1280, 1000)
    browser.get(summary.path.as_uri())
    browser.execute_script("arguments[0].value = 1; arguments[0].dispatchEvent(new Event('input'));",  # the cursor off the points
                           browser.find_element("id", "slider"))
    drawn = browser.execute_script("""
      const canvas = document.getElementById('timeline'), ctx = canvas.getContext('2d'), ratio = canvas.width / canvas.clientWidth;
      return window.ANQ_TIMELINE.map(band => ({label: band.label, points: band.points.map(p => ({step: p.step,
        rgba: [...ctx.getImageData(Math.round(p.x * ratio), Math.round(p.y * ratio), 1, 1).data]}))}));""")
    band = next(b for b in drawn if b["label"].startswith("action change if the"))
    assert [p["step"] for p in band["points"]] == computed
    for point in band["points"]:
        red, green, blue, alpha = point["rgba"]
        assert alpha > 200 and blue > 150 and red < 120, f"no point drawn at step {point['step']}: {point['rgba']}"

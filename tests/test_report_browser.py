"""
The explanation report as a user sees it: opened in a real headless browser (Chromium, driven by
Selenium) at 1280 and 1920 px, its layout measured in the DOM.

Needs Debian's `chromium` and `chromium-driver` and `selenium` (the `test` extra). Where they are
missing the tests are skipped, except in CI (`SB3_ANQ_CI=1`, set by .ci/run, which installs them),
where a skip would hide a gap. Screenshots land in the test's tmp_path, or in
``$SB3_ANQ_SCREENSHOTS`` when that is set (to look at them).
"""

from __future__ import annotations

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
    from sb3_anq.explain.report import close_render_env, make_render_env

    try:
        env = make_render_env("InvertedPendulum-v4", 32, 32)
        env.reset(seed=0)
        env.render()
        close_render_env(env)  # a GL context left to the garbage collector blanks the next one
    except Exception as error:  # noqa: BLE001 - whatever the GL stack raises
        skip_or_fail(f"offscreen MuJoCo rendering (MUJOCO_GL={os.environ.get('MUJOCO_GL')}) fails: {error}. "
                     "Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0")


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    """Reports of tiny agents, made once per env: Pendulum-v1 (no simulator state to render), InvertedPendulum-v4 (rendered)."""
    folder = tmp_path_factory.mktemp("reports")
    paths: dict[str, pathlib.Path] = {}

    def report(env_id: str) -> pathlib.Path:
        if env_id not in paths:
            if env_id == "InvertedPendulum-v4":
                _need_offscreen_rendering()
            model = ANQ("MlpPolicy", env_id, seed=0, **SMALL)
            model.learn(1_500)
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

"""
The package metadata a user sees (`pip show sb3-anq`, importlib.metadata), read after an editable
install of this checkout: the interpreter's own install when it is one (CI: `pip install -e .`),
otherwise a throw-away editable install into a temporary prefix (nothing else is touched).
"""

from __future__ import annotations

import glob
import importlib.metadata
import importlib.util
import json
import os
import pathlib
import subprocess
import sys
import urllib.parse

import pytest

import sb3_anq

REPO = pathlib.Path(__file__).resolve().parents[1]
IN_CI = os.environ.get("SB3_ANQ_CI") == "1"
AUTHOR = "sb3-anq developers"


def _is_this_checkout(dist: importlib.metadata.Distribution) -> bool:
    direct_url = dist.read_text("direct_url.json")
    if not direct_url:
        return False
    info = json.loads(direct_url)
    url = info.get("url", "")
    if not (info.get("dir_info", {}).get("editable") and url.startswith("file://")):
        return False
    return pathlib.Path(urllib.parse.unquote(urllib.parse.urlparse(url).path)).resolve() == REPO


def _can_build_without_isolation() -> bool:
    """setuptools >= 70.1 has bdist_wheel itself; older ones need the `wheel` package."""
    try:
        version = tuple(int(part) for part in importlib.metadata.version("setuptools").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return False
    return version >= (70, 1) or importlib.util.find_spec("wheel") is not None


def _editable_metadata(tmp_path: pathlib.Path) -> importlib.metadata.Distribution:
    try:
        installed = importlib.metadata.distribution("sb3-anq")
    except importlib.metadata.PackageNotFoundError:
        installed = None
    if installed is not None and _is_this_checkout(installed):
        return installed
    # `pip install -e .` of this checkout into a prefix of its own: --ignore-installed leaves the
    # interpreter's install alone; without build isolation it needs no network.
    prefix = tmp_path / "prefix"
    command = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--ignore-installed", "--prefix", str(prefix),
               "-e", str(REPO)]
    if _can_build_without_isolation():
        command[4:4] = ["--no-build-isolation", "--no-index"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    if result.returncode != 0:
        reason = f"an editable install of {REPO} into {prefix} failed: {result.stderr.strip()[-600:]}"
        if IN_CI:
            pytest.fail(reason)
        pytest.skip(reason)
    sites = glob.glob(str(prefix / "lib" / "python*" / "site-packages"))
    dists = list(importlib.metadata.distributions(name="sb3-anq", path=sites))
    assert len(dists) == 1 and _is_this_checkout(dists[0]), f"no editable sb3-anq in {sites}"
    return dists[0]


def test_package_metadata_names_the_project_and_its_authors(tmp_path):
    dist = _editable_metadata(tmp_path)
    metadata = dist.metadata
    assert metadata["Name"] == "sb3-anq" and dist.version == sb3_anq.__version__
    assert metadata["Author"] == AUTHOR  # what `pip show sb3-anq` prints as Author
    assert metadata["Summary"].startswith("ANQ (Approximate Nearest-Neighbor Q Learning)")
    assert metadata["License"] == "MIT" or "MIT" in (metadata.get_all("License-Expression") or [])


def test_package_metadata_has_project_urls_and_ships_its_types(tmp_path):
    dist = _editable_metadata(tmp_path)
    urls = dict(entry.split(", ", 1) for entry in dist.metadata.get_all("Project-URL") or [])
    assert urls and all(url.startswith("https://") for url in urls.values()), urls
    assert "Typing :: Typed" in (dist.metadata.get_all("Classifier") or [])
    assert (REPO / "sb3_anq" / "py.typed").is_file()  # PEP 561; setup.cfg's package_data installs it
    assert "py.typed" in (REPO / "setup.cfg").read_text() and "sb3_anq/py.typed" in (REPO / "MANIFEST.in").read_text()


def test_license_and_citation_name_the_holder_the_paper_and_this_version():
    import yaml

    assert (REPO / "LICENSE").read_text().startswith("MIT License") and AUTHOR in (REPO / "LICENSE").read_text()
    citation = yaml.safe_load((REPO / "CITATION.cff").read_text())
    assert citation["cff-version"] == "1.2.0" and citation["license"] == "MIT"
    assert citation["version"] == sb3_anq.__version__
    assert [author["name"] for author in citation["authors"]] == [AUTHOR]
    paper = citation["preferred-citation"]
    assert paper["title"] == "ANQ: Approximate Nearest-Neighbor Q Learning" and paper["year"] == 2023
    assert "NeurIPS 2023" in paper["notes"]

"""
Every Python block of the README and of docs/ runs as written, with smaller budgets: the blocks of
one file run in order in one namespace (as a reader pastes them), in a temporary folder, after the
substitutions in ``SMALLER`` (fewer env steps, learning phases every 500 steps on a small memory).
The shell blocks are the RL Zoo and benchmark commands, which ``test_zoo.py`` and
``test_compare.py`` run with small budgets. Every relative link of a page names a file in the tree,
and no page numbers rounds of work (the published figures themselves: ``test_results_table.py``).
"""

import pathlib
import re

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]

#: (pattern, replacement): the budgets of a snippet, made test-sized.
SMALLER = [
    (r"\.learn\(\s*[\d_]+", ".learn(1_500"),
    (r"train_freq=[\d_]+", "train_freq=500"),
    (r"buffer_size=[\d_]+", "buffer_size=5_000"),
    (r"gradient_steps=[\d_]+", "gradient_steps=5"),
    (r"n_steps=[\d_]+", "n_steps=100"),
]


def python_blocks(path: pathlib.Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def test_the_docs_have_python_blocks():
    assert len(python_blocks(REPO / "README.md")) >= 2


@pytest.mark.parametrize("path", [p for p in DOCS if python_blocks(p)], ids=lambda p: str(p.relative_to(REPO)))
def test_python_blocks_run(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__docs__"}
    for number, block in enumerate(python_blocks(path), 1):
        for pattern, replacement in SMALLER:
            block = re.sub(pattern, replacement, block)
        try:
            exec(compile(block, f"{path.name} block {number}", "exec"), namespace)
        except Exception as error:  # noqa: BLE001 - say which block failed, with the code that ran
            pytest.fail(f"{path.name}, Python block {number} raised {type(error).__name__}: {error}\n{block}")


LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")
PAGES = [*DOCS, REPO / "CHANGELOG.md", REPO / "CONTRIBUTING.md"]


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_point_at_files_in_the_tree(path):
    """A link or image of a page names a file or folder that exists (results/ and docs/ are pruned)."""
    missing = [target for target in LINK.findall(path.read_text())
               if "://" not in target and not target.startswith("mailto:")
               and not (path.parent / target).exists()]
    assert not missing, f"{path.name} links to {missing}"


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_pages_speak_of_versions_commits_and_issues_not_rounds_of_work(path):
    rounds = re.findall(r"^.*\bsess(?:ion|ions) [0-9]+.*$", path.read_text(), flags=re.I | re.M)
    assert not rounds, f"{path.name}: {rounds[:3]}"

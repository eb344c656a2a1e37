"""
Every Python block of the README and of docs/ runs as written, with smaller budgets: the blocks of
one file run in order in one namespace (as a reader pastes them), in a temporary folder, after the
substitutions in ``SMALLER`` (fewer env steps, learning phases every 500 steps on a small memory).
The shell blocks are the RL Zoo and benchmark commands, which ``test_zoo.py`` and
``test_compare.py`` run with small budgets. Every relative link of a page names a file in the tree,
and no page numbers rounds of work (the published figures themselves: ``test_results_table.py``).
"""

import importlib
import importlib.util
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


# ------------------------------------------------------------------ the commands the pages print
#: A printed command: a line of a shell block (```bash or a bare fence) or an inline code span.
SHELL_LANGUAGES = {"", "bash", "sh", "shell", "console"}
INLINE_CODE = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
RUN_MODULE = re.compile(r"\bpython3? -m ([A-Za-z_][\w.]*)")
#: An inline code span that is a command (not a name in prose).
INLINE_COMMAND = re.compile(r"^(?:\w+=\S+ )*(?:python3?|bash|pytest|pip|rl_zoo3|sphinx-build) ")
#: An import path of the project's own packages inside a command (a rule named by its path, ...).
IMPORT_PATH = re.compile(r"(?<![\w./-])((?:benchmarks|research|sb3_anq)(?:\.[A-Za-z_]\w*)+)")
SCRIPT = re.compile(r"(?<![\w./-])((?:benchmarks|research|tests|examples)/[\w./-]+\.(?:py|sh))\b")

#: Names a page prints that do not exist in this tree, each with why it is known. strict: once the
#: name exists again (or the page stops printing it), the case fails until it is taken out of here.
KNOWN_STALE = {
    # The Hopper table's command for the ARS entry, written by benchmarks/table.py (its Figure's
    # command), names the rule as it was called at the run's commit (30c0eef); the rule is now
    # acting_rule="elite_ars". The command belongs to benchmarks/table.py, not to the page.
    ("docs/results.md", "benchmarks.ars_rule.ARSCorrected"),
}


def shell_and_prose(path: pathlib.Path) -> tuple[list[str], list[str]]:
    """The lines of a page's shell blocks, and its lines outside any fenced block."""
    shell, prose, fence = [], [], None  # fence: the language of the open fenced block, None outside one
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fence = line[3:].strip() if fence is None else None
        elif fence is None:
            prose.append(line)
        elif fence in SHELL_LANGUAGES:
            shell.append(line)
    return shell, prose


def printed_commands(path: pathlib.Path) -> list[str]:
    """The commands of a page: the lines of its shell blocks, and its inline code spans that are commands."""
    shell, prose = shell_and_prose(path)
    spans = [span for span in INLINE_CODE.findall("\n".join(prose)) if INLINE_COMMAND.match(span)]
    return [command for command in shell + spans if command.strip() and not command.lstrip().startswith("#")]


def named_in_commands() -> list[tuple[str, str, str]]:
    """(page, kind, name) for every module, import path and script a page's commands name."""
    found: dict[tuple[str, str], str] = {}  # (page, name): kind, one case each (a `-m` module is an import path too)
    for path in DOCS:
        page = str(path.relative_to(REPO))
        for command in printed_commands(path):
            command = command.split(" #", 1)[0]  # a trailing comment is prose
            for kind, pattern in (("module", RUN_MODULE), ("import path", IMPORT_PATH), ("script", SCRIPT)):
                for name in pattern.findall(command):
                    found.setdefault((page, name.rstrip(".")), kind)
    return [(page, kind, name) for (page, name), kind in found.items()]


def resolve(dotted: str) -> str | None:
    """None if ``dotted`` is a module, or an attribute path under one, of this tree; else what is missing."""
    parts = dotted.split(".")
    for split in range(len(parts), 0, -1):
        module_name = ".".join(parts[:split])
        try:
            spec = importlib.util.find_spec(module_name)
        except (ImportError, ValueError):  # a parent is a module, not a package
            spec = None
        if spec is None:
            continue
        obj = importlib.import_module(module_name)
        for depth, attribute in enumerate(parts[split:], split + 1):
            if not hasattr(obj, attribute):
                return f"{'.'.join(parts[:depth - 1])} has no {attribute!r}"
            obj = getattr(obj, attribute)
        return None
    return f"no module {parts[0]!r} (nor any prefix of {dotted!r}) can be imported from the repository root"


def _case(page: str, kind: str, name: str):
    marks = [pytest.mark.xfail(strict=True, reason="known stale, see KNOWN_STALE")] if (page, name) in KNOWN_STALE else []
    return pytest.param(page, kind, name, marks=marks, id=f"{page}:{name}")


NAMED = named_in_commands()


def test_the_pages_print_commands_that_name_modules():
    """The scan finds what the pages print: the README's RL Zoo runs, the report, the tables' commands."""
    names = {name for _, _, name in NAMED}
    assert {"rl_zoo3.train", "sb3_anq.explain", "benchmarks.compare", "benchmarks.table"} <= names, sorted(names)


@pytest.mark.parametrize(("page", "kind", "name"), [_case(*entry) for entry in NAMED])
def test_every_printed_command_names_what_exists(page, kind, name, monkeypatch):
    """`python -m X`, the project's import paths (``acting_rule='research.module.Rule'``) and scripts a command names exist."""
    monkeypatch.syspath_prepend(str(REPO))  # as the commands run: from the repository root
    if kind == "script":
        assert (REPO / name).is_file(), f"{page} prints a command that runs {name}, which is not in the tree"
        return
    missing = resolve(name)
    assert missing is None, f"{page} prints a command naming the {kind} {name}: {missing}"


def test_the_hyperparameters_page_names_every_argument():
    """docs/hyperparameters.md names each argument of ANQ, of its policy and of the public acting rules."""
    import inspect

    from sb3_anq import ANQ, ANQPolicy
    from sb3_anq.anq.acting import ACTING_RULES

    text = (REPO / "docs" / "hyperparameters.md").read_text()
    named = set(re.findall(r"`(?:[\w.]+\.)?(\w+)(?:[=:][^`]*)?`", text))  # `name`, `policy_kwargs.name`, `name=...`
    given = {"self", "_init_setup_model", "observation_space", "action_space", "lr_schedule", "embed"}
    missing = {}
    for owner in (ANQ, ANQPolicy, *ACTING_RULES.values()):
        parameters = inspect.signature(owner.__init__).parameters.values()
        names = [p.name for p in parameters if p.name not in given and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]
        if [name for name in names if name not in named]:
            missing[owner.__name__] = [name for name in names if name not in named]
    assert not missing, f"docs/hyperparameters.md does not name {missing}"


TREE_PATH = re.compile(r"(?<![\w./-])((?:sb3_anq|benchmarks|research|tests|examples|hyperparams)/[\w./-]*\w)")


@pytest.mark.parametrize("path", [*DOCS, REPO / "CONTRIBUTING.md"], ids=lambda p: str(p.relative_to(REPO)))
def test_the_files_and_names_a_page_cites_exist(path, monkeypatch):
    """A code span's file of the tree (`sb3_anq/memory/`, `tests/test_x.py`) and import path (`sb3_anq.x.Y`) exist."""
    monkeypatch.syspath_prepend(str(REPO))
    spans = set(INLINE_CODE.findall("\n".join(shell_and_prose(path)[1])))
    missing = sorted({name for span in spans for name in TREE_PATH.findall(span) if not (REPO / name).exists()})
    unresolved = sorted({f"{name} ({why})" for span in spans for name in IMPORT_PATH.findall(span)
                         if (why := resolve(name.rstrip("."))) is not None})
    assert not missing and not unresolved, f"{path.name} cites files {missing} and names {unresolved} that this tree lacks"

"""The published results tables are what the run folders in results/ give (benchmarks.table)."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import pytest

from benchmarks import table
from benchmarks.provenance import dump_config, load_config, parse_params

REPO = Path(__file__).resolve().parents[1]


def test_published_tables_are_what_the_run_folders_give(capsys):
    """Fails when a figure in README.md or docs/results.md differs from results/ (fix: python -m benchmarks.table)."""
    assert table.main(["--check"]) == 0, capsys.readouterr().out


@pytest.mark.parametrize("figure", table.FIGURES, ids=lambda f: f"{f.folder}:{'/'.join(f.labels)}")
def test_every_published_figure_is_traceable(figure):
    """Every seed names a commit of the history and its hyperparameters; a figure's seeds ran one configuration."""
    assert table.problems(figure) == []
    seeds = table.load_seeds(figure)
    if seeds is None:  # a run not in the tree yet: published as "not in results/ yet"
        assert table.cells(figure)["mean"] == table.PENDING
        return
    for seed in seeds:
        assert len(seed.commit) == 7 and _has_commit(seed.commit), f"{figure.folder} seed {seed.seed}: {seed.commit}"
        assert seed.config["policy"] == "MlpPolicy" and "n_timesteps" in seed.config


def test_results_holds_only_the_runs_behind_published_figures():
    folders = {REPO / f.folder for f in table.FIGURES}
    runs = {path.parent for path in (REPO / "results").rglob("evaluations.csv")}
    assert runs <= folders, f"run folders no table publishes: {sorted(map(str, runs - folders))}"
    for folder in runs:
        for done in folder.glob("done_*.json"):
            label = done.stem.removeprefix("done_").rpartition("_seed")[0]
            assert any(label in f.labels for f in table.FIGURES if REPO / f.folder == folder), done
    tracked = subprocess.run(["git", "ls-files", "results"], cwd=REPO, capture_output=True, text=True).stdout.split()
    assert not [p for p in tracked if p.endswith(".png")], "curves are not kept in the tree (results/.gitignore)"


def _fake_folder(root: Path, returns: dict[int, list[float]], commit: str = "abcdef1234", label: str = "anq",
                 config: dict | None = None) -> Path:
    folder = root / "results" / "fake" / "Pendulum-v1"
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "evaluations.csv", "a", newline="") as f:
        writer = csv.writer(f)
        if f.tell() == 0:
            writer.writerow(["algo", "seed", "timestep", "train_seconds", "mean_return", "std_return", "n_episodes"])
        for seed, values in returns.items():
            for i, value in enumerate(values, 1):
                writer.writerow([label, seed, 1000 * i, 60.0 * i, value, 1.0, 10])
    for seed, values in returns.items():
        done = {"settings": {"n_timesteps": 1000 * len(values), "params": []},
                "summary": {"train_seconds": 60.0 * len(values), "timesteps": 1000 * len(values)},
                "machine": {"cpu": {"model": "Intel(R) Xeon(R) Processor @ 2.80GHz"}, "sb3_anq_commit": commit}}
        (folder / f"done_{label}_seed{seed}.json").write_text(json.dumps(done))
        (folder / f"config_{label}_seed{seed}.yml").write_text(
            dump_config(config or {"policy": "MlpPolicy", "n_timesteps": 1e6, "train_freq": 2000}, "test"))
    return folder


FAKE = table.Figure("fake", "results/fake/Pendulum-v1", 2000, "the entry", readme=False, command="python -m x")


def test_cells_are_mean_and_std_over_seeds_of_the_last_evaluation_within_the_budget(tmp_path):
    _fake_folder(tmp_path, {0: [-900, -300, 5000], 1: [-700, -100, 5000]})  # the third evaluation: past 2000 steps
    cells = table.cells(FAKE, tmp_path)
    assert cells["mean"] == "-200 ± 100" and cells["per_seed"] == "-300 / -100" and cells["n"] == "2"
    assert cells["best"] == "-200 ± 100" and cells["minutes"] == "3"  # 3 evaluations of 60 s
    assert cells["steps"] == "2k"  # trained 3000 steps, counted up to the budget
    assert cells["machine"] == "Intel Xeon" and cells["commit"] == "abcdef1"
    assert table.problems(FAKE, tmp_path) == []


def test_a_missing_folder_is_a_rerun_in_progress_not_a_number(tmp_path):
    cells = table.cells(FAKE, tmp_path)
    assert cells["mean"] == table.PENDING and set(cells.values()) == {table.PENDING, "-"}


def test_untraceable_seeds_are_named(tmp_path):
    folder = _fake_folder(tmp_path, {0: [-300, -300]}, commit="abcdef1234")
    _fake_folder(tmp_path, {1: [-100, -100]}, commit="abcdef1234",
                 config={"policy": "MlpPolicy", "n_timesteps": 1e6, "train_freq": 4000})
    assert any("different hyperparameters" in p for p in table.problems(FAKE, tmp_path))
    (folder / "config_anq_seed1.yml").unlink()
    assert any("no config_anq_seed1.yml" in p for p in table.problems(FAKE, tmp_path))
    _fake_folder(tmp_path, {2: [-100, -100]}, commit="abcdef1234+dirty")
    assert table.cells(FAKE, tmp_path)["commit"] == "abcdef1, abcdef1+dirty"
    assert any("seed 2 ran with uncommitted changes" in p for p in table.problems(FAKE, tmp_path))


def test_check_finds_a_published_figure_that_differs(tmp_path, monkeypatch):
    _fake_folder(tmp_path, {0: [-300, -300], 1: [-100, -100]})
    (tmp_path / "README.md").write_text("# x\n<!-- table:readme -->\n<!-- /table:readme -->\n")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "results.md").write_text("# R\n<!-- table:fake -->\nold\n<!-- /table:fake -->\ntail\n")
    monkeypatch.setattr(table, "ROOT", tmp_path)
    monkeypatch.setattr(table, "FIGURES", (FAKE,))
    assert table.main(["--check"]) == 1  # the tables are empty or stale
    assert table.main([]) == 0 and table.main(["--check"]) == 0  # rebuilt, then equal
    text = (tmp_path / "docs" / "results.md").read_text()
    assert "| -200 ± 100 | -300 / -100 |" in text and "python -m x" in text and text.endswith("tail\n")
    path = tmp_path / "docs" / "results.md"
    path.write_text(text.replace("-200 ± 100", "-150 ± 100"))  # a figure edited by hand
    assert table.main(["--check"]) == 1


def _has_commit(commit: str) -> bool:
    return subprocess.run(["git", "cat-file", "-e", f"{commit}^{{commit}}"], cwd=REPO, capture_output=True).returncode == 0


@pytest.mark.skipif(not _has_commit("d4a2521"), reason="needs the git history (not a shallow clone)")
def test_provenance_resolves_the_entry_at_a_commit_like_the_zoo():
    from benchmarks.provenance import resolve

    done = {"settings": {"params": ["buffer_size:250000"]}, "machine": {"sb3_anq_commit": "d4a2521ccd8257fb"}}
    hyperparams, source = resolve(done, "Hopper-v4", "anq")
    assert hyperparams["buffer_size"] == 250000 and hyperparams["elite_neighbors"] == 16
    assert source.startswith("resolved: hyperparams/anq.yml at d4a2521, entry Hopper-v4 + -params buffer_size:250000")
    assert parse_params(["noise_type:'ornstein-uhlenbeck'", "gamma:0.9999"]) == {"noise_type": "ornstein-uhlenbeck",
                                                                                "gamma": 0.9999}
    kept = REPO / "results" / "hopper_300k" / "Hopper-v4"
    assert load_config(kept / "config_anq-m250_seed0.yml") == load_config(kept / "config_anq_seed9.yml")

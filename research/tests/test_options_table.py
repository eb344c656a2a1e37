"""The options table (``research.options_table``): each option paired by seed with the entry, judged by its rule."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from benchmarks import table
from research import options_table
from test_results_table import FAKE, _fake_folder, _has_commit

REPO = Path(__file__).resolve().parents[2]


def test_the_options_table_is_what_the_run_folders_give(capsys):
    """Fails when the options table of docs/results.md differs from the runs (fix: python -m research.options_table)."""
    assert options_table.main(["--check"]) == 0, capsys.readouterr().out


@pytest.mark.parametrize("figure", options_table.FIGURES, ids=lambda f: f"{f.folder}:{'/'.join(f.labels)}")
def test_every_option_run_is_traceable(figure):
    assert table.problems(figure) == []
    for seed in table.load_seeds(figure) or []:
        assert len(seed.commit) == 7 and _has_commit(seed.commit), f"{figure.folder} seed {seed.seed}: {seed.commit}"


def test_research_results_holds_only_the_runs_of_the_options():
    folders = {REPO / f.folder for f in options_table.FIGURES}
    runs = {path.parent for path in (REPO / "research" / "results").rglob("evaluations.csv")}
    assert runs <= folders, f"run folders no option names: {sorted(map(str, runs - folders))}"
    tracked = subprocess.run(["git", "ls-files", "research/results"], cwd=REPO, capture_output=True, text=True).stdout.split()
    assert not [p for p in tracked if p.endswith(".png")]


def test_options_pair_with_the_entry_by_seed_and_take_their_rules_verdict(tmp_path, monkeypatch):
    from dataclasses import replace

    _fake_folder(tmp_path, {0: [100, 1000], 1: [100, 400], 2: [100, 900]}, label="anq")
    _fake_folder(tmp_path, {0: [100, 900], 1: [100, 1000]}, label="anq-x")
    entry, option = replace(FAKE, labels=("anq",)), replace(FAKE, labels=("anq-x",), what="option x")
    rule = options_table.screen(2, lambda o, e: (o - e).mean() > 0)
    monkeypatch.setattr(options_table, "PAIRED", (options_table.Paired("option x", option, entry, "seeds 0-1, paired mean > 0", rule),))
    row = options_table.options_table(tmp_path).splitlines()[2]
    # differences -100 and +600: mean +250, SE = std (ddof 1) 495 / sqrt(2)
    assert row.startswith("| option x | seeds 0-1, paired mean > 0 | 0, 1 | 900 / 1000 | 1000 / 400 | +250 ± 350 | screen passed |")
    assert rule(np.array([900.0]), np.array([1000.0])) == "screen unfinished: 1 of its 2 seeds measured"


def test_the_judged_rule_keeps_a_gain_of_100_at_one_and_a_half_standard_errors():
    entry = np.full(10, 800.0)
    assert options_table.judged(entry + np.array([150, 250] * 5), entry) == "kept"  # +200, SE 16
    assert options_table.judged(entry + np.array([-300, 500] * 5), entry) == "not kept"  # +100, SE 133
    assert options_table.judged(entry[:4] - 150, entry[:4]) == "stopped for futility"
    assert options_table.judged(entry[:6] + 300, entry[:6]) == "unjudged: 6 of its 10 seeds measured"


def test_the_hopping_rule_keeps_only_a_mean_of_1500_with_seven_seeds_above_1200_and_a_paired_win():
    from research.options_table import judged_hopping
    entry = np.full(10, 1050.0)
    assert judged_hopping(np.full(4, 1000.0), entry[:4]) == "stopped for futility"
    assert judged_hopping(np.full(6, 2000.0), entry[:6]) == "unjudged: 6 of its 10 seeds measured"
    assert judged_hopping(np.array([2500.0] * 6 + [1000.0] * 4), entry) == "not kept"  # six above 1200
    assert judged_hopping(np.array([2000.0] * 7 + [1000.0] * 3), entry) == "kept"

"""The options under measurement, paired seed by seed with the entry: the table ``options`` of docs/results.md.

    python -m research.options_table            # rewrite the table in docs/results.md
    python -m research.options_table --check    # exit 1 (and show the difference) where it differs

Runs are deterministic on one CPU model, not across models, so each option's seed is compared with the
entry's same seed on the same model; a row gives the seeds both have, their paired difference and the
verdict of the option's rule (docs/research/learning-redesign.md, written before its first result). The
figures are read as ``benchmarks.table`` reads the published ones; the run folders of the options are
under ``research/results/``, and the commands that made them follow the table.
"""

from __future__ import annotations

import argparse
import difflib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.table import ARS_300K, ROOT, Figure, _counted, load_seeds, problems, replace_between

#: The entry of 0.2 on the machine kind the options ran on (Intel Xeon): the baseline they pair with.
ENTRY_XEON = Figure("hopper", "research/results/hopper_entry_300k_xeon/Hopper-v4", 300_000,
                    "the elite rule, the 0.2.0 entry (acting_rule elite), on Intel Xeon", readme=False,
                    command="python -m benchmarks.compare --envs Hopper-v4 --algos anq --n-timesteps 300000 "
                            "--seeds 0 1 2 3 4 5 6 7 8 9 --jobs 1 --out research/results/hopper_entry_300k_xeon")
#: The entry of 0.3.0a0 (elite_ars, its ARS scored by the full return) on AMD EPYC, where the ARS-offset arms ran.
ENTRY_AMD = Figure("hopper", "research/results/hopper_entry_300k_amd/Hopper-v4", 300_000,
                   "the 0.3.0a0 entry (acting_rule elite_ars, ARS scored by the full return), on AMD EPYC", readme=False,
                   command="python -m benchmarks.compare --envs Hopper-v4 --algos anq --n-timesteps 300000 "
                           "--seeds 0 1 2 3 4 5 6 7 8 9 --jobs 2 --threads 1 --out research/results/hopper_entry_300k_amd")
AWR_300K = Figure("hopper", "research/results/hopper_awr_300k/Hopper-v4", 300_000,
                  "the advantage-weighted rule (research/awr_rule.py), a screen", labels=("anq-awr",), readme=False,
                  command="python -m benchmarks.compare --envs Hopper-v4 --algos anq-awr --variant anq-awr=anq --hyperparams "
                          "\"anq-awr:policy_kwargs:dict(acting_rule='research.awr_rule.AdvantageWeighted')\" "
                          "--n-timesteps 300000 --seeds 0 --out research/results/hopper_awr_300k")
OFFSETS_300K = tuple(
    Figure("hopper", "research/results/hopper_offset_300k/Hopper-v4", 300_000,
           f"the elite ranked by return {offset} a step (research/offset_rule.py), a screen",
           labels=(f"anq-offset{offset}",), readme=False,
           command="python -m benchmarks.compare --envs Hopper-v4 --algos anq-offset-0.25 anq-offset-0.75 --variant "
                   "anq-offset-0.25=anq anq-offset-0.75=anq --hyperparams " + " ".join(
                       f"\"anq-offset{o}:policy_kwargs:dict(acting_rule='research.offset_rule.OffsetElite', "
                       f"acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16, offset={o}))\"" for o in ("-0.25", "-0.75"))
                   + " --n-timesteps 300000 --seeds 0 1 2 3 --jobs 2 --out research/results/hopper_offset_300k")
    for offset in ("-0.25", "-0.75"))


def _ars_offset(label: str, rule: str, offset: str, seeds: str, out: str) -> str:
    """The command of an ARS-offset arm (``research/ars_offset.py``): its rule with the offset and noise-free pairs."""
    return (f"python -m benchmarks.compare --envs Hopper-v4 --algos {label} --variant {label}=anq --hyperparams "
            f"\"{label}:policy_kwargs:dict(acting_rule='research.ars_offset.{rule}', acting_rule_kwargs=dict("
            f"elite_episodes=10, elite_neighbors=16, alive_bonus_offset={offset}, noise_free_pairs=True))\" "
            f"--n-timesteps 300000 --seeds {seeds} --jobs 2 --out {out}")


ARS_OFFSET_SCREEN = tuple(
    Figure("hopper", "research/results/hopper_ars_offset_screen/Hopper-v4", 300_000,
           f"ARS scored with the offset {offset} a step, noise-free pairs (research/ars_offset.py), a screen",
           labels=(label,), readme=False,
           command=_ars_offset(label, "OffsetARS", offset, "11 13", "research/results/hopper_ars_offset_screen"))
    for label, offset in (("anq-ars-off1", "-1.0"), ("anq-ars-off05", "-0.5")))
ARS_OFFSET_300K = Figure("hopper", "research/results/hopper_ars_offset_300k/Hopper-v4", 300_000,
                         "ARS scored with the offset -1 a step, noise-free pairs (research/ars_offset.py)",
                         labels=("anq-ars-off1",), readme=False,
                         command=_ars_offset("anq-ars-off1", "OffsetARS", "-1.0", "0 1 2 3 4 5 6 7 8 9",
                                             "research/results/hopper_ars_offset_300k"))
BASE_REPLAY_SCREEN = Figure("hopper", "research/results/hopper_ars_base_screen/Hopper-v4", 300_000,
                            "the elite replaying its base actions, ARS scored with the offset -1, noise-free pairs "
                            "(research/ars_offset.py), a screen", labels=("anq-ars-base",), readme=False,
                            command=_ars_offset("anq-ars-base", "BaseReplayARS", "-1.0", "11 13",
                                                "research/results/hopper_ars_base_screen"))
BASE_REPLAY_300K = Figure("hopper", "research/results/hopper_ars_base_300k/Hopper-v4", 300_000,
                          "the elite replaying its base actions, ARS scored with the offset -1, noise-free pairs "
                          "(research/ars_offset.py)", labels=("anq-ars-base",), readme=False,
                          command=_ars_offset("anq-ars-base", "BaseReplayARS", "-1.0", "0 1 2 3 4 5 6 7 8 9",
                                              "research/results/hopper_ars_base_300k"))
STAND_FIRST_SCREEN = Figure("hopper", "research/results/hopper_stand_first_screen/Hopper-v4", 300_000,
                            "stand first: the offset only while the elite stands (research/ars_offset.py), a screen",
                            labels=("anq-stand-first",), readme=False,
                            command="python -m benchmarks.compare --envs Hopper-v4 --algos anq-stand-first --variant "
                                    "anq-stand-first=anq --hyperparams \"anq-stand-first:policy_kwargs:dict(acting_rule="
                                    "'research.ars_offset.StandFirstARS', acting_rule_kwargs=dict(elite_episodes=10, "
                                    "elite_neighbors=16, alive_bonus_offset=-1.0))\" --n-timesteps 300000 --seeds 4 6 9 "
                                    "--jobs 1 --threads 1 --out research/results/hopper_stand_first_screen")
STAND_FIRST_300K = Figure("hopper", "research/results/hopper_stand_first_300k/Hopper-v4", 300_000,
                          "stand first: the offset only while the elite stands (research/ars_offset.py)",
                          labels=("anq-stand-first",), readme=False,
                          command=STAND_FIRST_SCREEN.command.replace("--seeds 4 6 9", "--seeds 0 1 2 3 4 5 6 7 8 9")
                          .replace("hopper_stand_first_screen", "hopper_stand_first_300k"))
WALKER2D_ENTRY = Figure("walker2d", "results/walker2d_side_300k/Walker2d-v4", 300_000, "the entry", readme=False)


def _elite_ars_screen(env: str, offset: str, out: str) -> str:
    """The command of an elite_ars screen on another locomotion task: seeds 0-2 at 300k with ARS's offset ``offset``."""
    return (f"python -m benchmarks.compare --envs {env} --algos anq-ars --variant anq-ars=anq --hyperparams "
            f"\"anq-ars:policy_kwargs:dict(acting_rule='elite_ars', acting_rule_kwargs=dict(elite_episodes=10, "
            f"elite_neighbors=16, alive_bonus_offset={offset}))\" --n-timesteps 300000 --seeds 0 1 2 --jobs 1 --threads 1 "
            f"--out {out}")


WALKER2D_ARS_SCREEN = Figure("walker2d", "research/results/walker2d_ars_screen/Walker2d-v4", 300_000,
                             "elite_ars with the offset -1, a screen", labels=("anq-ars",), readme=False,
                             command=_elite_ars_screen("Walker2d-v4", "-1.0", "research/results/walker2d_ars_screen"))
WALKER2D_ARS_COMMAND = ("python -m benchmarks.compare --envs Walker2d-v4 --algos anq anq-ars --variant anq-ars=anq "
                        "--hyperparams \"anq-ars:policy_kwargs:dict(acting_rule='elite_ars', acting_rule_kwargs=dict("
                        "elite_episodes=10, elite_neighbors=16, alive_bonus_offset=-1.0))\" --n-timesteps 300000 "
                        "--seeds 0 1 2 3 4 5 6 7 8 9 --jobs 2 --threads 1 --out research/results/walker2d_ars_300k")
WALKER2D_ARS_300K = Figure("walker2d", "research/results/walker2d_ars_300k/Walker2d-v4", 300_000,
                           "elite_ars with the offset -1", labels=("anq-ars",), readme=False, command=WALKER2D_ARS_COMMAND)
WALKER2D_ENTRY_10 = Figure("walker2d", "research/results/walker2d_ars_300k/Walker2d-v4", 300_000,
                           "the entry (elite, normalised inputs), the ten seeds the arm pairs with", readme=False,
                           command=WALKER2D_ARS_COMMAND)
HALFCHEETAH_ENTRY = Figure("halfcheetah", "results/halfcheetah_side_300k/HalfCheetah-v4", 300_000, "the entry", readme=False)
HALFCHEETAH_ARS_SCREEN = Figure("halfcheetah", "research/results/halfcheetah_ars_screen/HalfCheetah-v4", 300_000,
                                "elite_ars with the offset 0, a screen", labels=("anq-ars",), readme=False,
                                command=_elite_ars_screen("HalfCheetah-v4", "0.0",
                                                          "research/results/halfcheetah_ars_screen"))
#: Every run folder of research/results/ is one of these.
FIGURES: tuple[Figure, ...] = (ENTRY_XEON, ENTRY_AMD, AWR_300K, *OFFSETS_300K, *ARS_OFFSET_SCREEN, ARS_OFFSET_300K, BASE_REPLAY_SCREEN,
                               BASE_REPLAY_300K, STAND_FIRST_SCREEN,
                               STAND_FIRST_300K, WALKER2D_ARS_SCREEN, WALKER2D_ARS_300K, WALKER2D_ENTRY_10,
                               HALFCHEETAH_ARS_SCREEN)


def screen(seeds: int, passes: Callable[[np.ndarray, np.ndarray], bool]) -> Callable[[np.ndarray, np.ndarray], str]:
    """A screen on the first ``seeds`` paired seeds: ``passes(option finals, entry finals)``."""
    def decide(option: np.ndarray, entry: np.ndarray) -> str:
        if len(option) < seeds:
            return f"screen unfinished: {len(option)} of its {seeds} seeds measured"
        return "screen passed" if passes(option[:seeds], entry[:seeds]) else "screen not passed"
    return decide


def ten_seeds(option: np.ndarray, entry: np.ndarray, futile: Callable[[np.ndarray, np.ndarray], bool],
              kept: Callable[[np.ndarray, float, float], bool]) -> str:
    """A ten-seed rule: ``futile(option, entry)`` on seeds 0-3 stops it; on ten seeds ``kept(option, paired mean
    difference, its SE)`` decides."""
    if len(option) >= 4 and futile(option[:4], entry[:4]):
        return "stopped for futility"
    if len(option) < 10:
        return f"unjudged: {len(option)} of its 10 seeds measured"
    difference = option - entry
    mean, se = difference.mean(), difference.std(ddof=1) / np.sqrt(len(difference))
    return "kept" if kept(option, mean, se) else "not kept"


def judged(option: np.ndarray, entry: np.ndarray) -> str:
    """Ten seeds: kept if the paired mean difference is >= +100 and >= 1.5 SE; futile below -100 after 4."""
    return ten_seeds(option, entry, lambda o, e: (o - e).mean() < -100,
                     lambda o, mean, se: mean >= 100 and mean >= 1.5 * se)


def judged_hopping(option: np.ndarray, entry: np.ndarray) -> str:
    """The ARS-offset arms' ten seeds: kept if the mean is >= 1500 with >= 7 seeds above 1200 and the paired
    difference >= +300 and >= 1.5 SE; futile if the mean of seeds 0-3 is below 1100."""
    return ten_seeds(option, entry, lambda o, e: o.mean() < 1100,
                     lambda o, mean, se: o.mean() >= 1500 and (o > 1200).sum() >= 7 and mean >= 300 and mean >= 1.5 * se)


def judged_standing_to_hopping(option: np.ndarray, entry: np.ndarray) -> str:
    """Stand first's ten seeds: kept if the mean is >= 1800 with >= 8 seeds above 1500 and the paired difference
    >= +100 and >= 1.5 SE; futile if the mean of seeds 0-3 is below the entry's there by more than 300."""
    return ten_seeds(option, entry, lambda o, e: (o - e).mean() < -300,
                     lambda o, mean, se: o.mean() >= 1800 and (o > 1500).sum() >= 8 and mean >= 100 and mean >= 1.5 * se)


@dataclass(frozen=True)
class Paired:
    """An option's runs against the entry's, paired by seed on one CPU model: the differences decide by ``rule``."""

    name: str  # the option, by its name on the research page
    option: Figure
    entry: Figure | tuple[Figure, ...]  # the entry's runs, on one machine kind or several
    rule: str  # in words
    decide: Callable[[np.ndarray, np.ndarray], str]
    absolute: bool = False  # the rule reads the option's returns alone (decided where the entry has no pair)


OPTION_3 = "the ARS-corrected elite regression (now elite_ars)"
PAIRED: tuple[Paired, ...] = (
    Paired("the advantage-weighted rule (research/awr_rule.py)", AWR_300K, ENTRY_XEON,
           "screen: seeds 0-1, mean >= the entry's - 100 or one seed >= 950",
           screen(2, lambda o, e: o.mean() >= e.mean() - 100 or (o >= 950).any())),
    *(Paired(f"the elite ranked by return {offset} a step (research/offset_rule.py)", figure, ENTRY_XEON,
             "screen: seeds 0-3, paired mean difference > 0", screen(4, lambda o, e: (o - e).mean() > 0))
      for offset, figure in zip(("-0.25", "-0.75"), OFFSETS_300K)),
    Paired(OPTION_3, ARS_300K, ENTRY_XEON, "screen: seeds 0-1, mean >= the entry's - 100 or one seed >= 950",
           screen(2, lambda o, e: o.mean() >= e.mean() - 100 or (o >= 950).any())),
    Paired(OPTION_3, ARS_300K, ENTRY_XEON, "judged: seeds 0-9, paired mean difference >= +100 and >= 1.5 SE; "
           "futile below -100 after seeds 0-3", judged),
    *(Paired(f"ARS scored with the offset {offset} a step, noise-free pairs, a screen (research/ars_offset.py)", figure,
             ENTRY_XEON, "screen: seeds 11 and 13, the higher arm's mean >= 1200 (the research page)",
             screen(2, lambda o, e: bool(o.mean() >= 1200)), absolute=True)
      for offset, figure in zip(("-1", "-0.5"), ARS_OFFSET_SCREEN)),
    Paired("ARS scored with the offset -1 a step, noise-free pairs (research/ars_offset.py)", ARS_OFFSET_300K, (ENTRY_XEON, ENTRY_AMD),
           "judged: seeds 0-9, mean >= 1500, >= 7 seeds above 1200, paired difference >= +300 and >= 1.5 SE; "
           "futile below a mean of 1100 after seeds 0-3", judged_hopping),
    Paired("the elite replaying its base actions, a screen (research/ars_offset.py)", BASE_REPLAY_SCREEN, ENTRY_XEON,
           "screen: seeds 11 and 13, mean >= 1200 and above the offset -1 arm's (1442)",
           screen(2, lambda o, e: bool(o.mean() >= 1200 and o.mean() > 1442)), absolute=True),
    Paired("the elite replaying its base actions (research/ars_offset.py)", BASE_REPLAY_300K, (ENTRY_XEON, ENTRY_AMD),
           "judged: seeds 0-9, mean >= 1500, >= 7 seeds above 1200, paired difference >= +300 and >= 1.5 SE; "
           "futile below a mean of 1100 after seeds 0-3", judged_hopping),
    Paired("stand first, a screen (research/ars_offset.py)", STAND_FIRST_SCREEN, BASE_REPLAY_300K,
           "screen: seeds 4, 6 and 9, mean >= 1200 (the entry there, the base-replay arm's runs: 614)",
           screen(3, lambda o, e: bool(o.mean() >= 1200)), absolute=True),
    Paired("stand first (research/ars_offset.py)", STAND_FIRST_300K, BASE_REPLAY_300K,
           "judged: seeds 0-9, mean >= 1800, >= 8 seeds above 1500, paired difference against the entry >= +100 and "
           ">= 1.5 SE; futile if seeds 0-3 are below the entry's there by more than 300 on average",
           judged_standing_to_hopping),
    Paired("Walker2d-v4: elite_ars with the offset -1, a screen (the research page)", WALKER2D_ARS_SCREEN, WALKER2D_ENTRY,
           "screen: seeds 0-2, paired mean difference >= +100", screen(3, lambda o, e: bool((o - e).mean() >= 100))),
    Paired("Walker2d-v4: elite_ars with the offset -1 (the research page)", WALKER2D_ARS_300K, WALKER2D_ENTRY_10,
           "judged: seeds 0-9, paired mean difference >= +100 and >= 1.5 SE",
           lambda o, e: ten_seeds(o, e, lambda o, e: False, lambda o, mean, se: mean >= 100 and mean >= 1.5 * se)),
    Paired("HalfCheetah-v4: elite_ars with the offset 0, a screen (the research page)", HALFCHEETAH_ARS_SCREEN,
           HALFCHEETAH_ENTRY, "screen: seeds 0-2, paired mean difference >= +100",
           screen(3, lambda o, e: bool((o - e).mean() >= 100))),
)


def options_table(root: Path | None = None) -> str:
    """One row per paired option: the seeds both have on one CPU model, their difference and the rule's verdict;
    then the commands of the runs."""
    lines = ["| option | rule | seeds | option, per seed | entry, per seed | paired difference ± SE | verdict "
             "| machine | commit |", "|---|---|---:|---|---|---:|---|---|---|"]
    commands = []
    for paired in PAIRED:
        entries = paired.entry if isinstance(paired.entry, tuple) else (paired.entry,)
        option = load_seeds(paired.option, root) or []
        entry_by_seed = {(s.seed, s.cpu): s for figure in entries for s in load_seeds(figure, root) or []}
        pairs = [(o, entry_by_seed[o.seed, o.cpu]) for o in option if (o.seed, o.cpu) in entry_by_seed]
        if not pairs:
            finals = np.array([o.final for o in option])
            verdict = ("not measured" if not option else paired.decide(finals, finals) if paired.absolute
                       else "the entry is not measured on this machine kind")
            cells = ", ".join(str(o.seed) for o in option) or "-", " / ".join(f"{v:.0f}" for v in finals) or "-", "-", "-", verdict
        else:
            o_finals, e_finals = (np.array([p[i].final for p in pairs]) for i in (0, 1))
            difference = o_finals - e_finals
            se = f" ± {difference.std(ddof=1) / np.sqrt(len(pairs)):.0f}" if len(pairs) > 1 else ""
            cells = (", ".join(str(o.seed) for o, _ in pairs), " / ".join(f"{v:.0f}" for v in o_finals),
                     " / ".join(f"{v:.0f}" for v in e_finals), f"{difference.mean():+.0f}{se}",
                     paired.decide(o_finals, e_finals))
        machine = _counted([s.cpu for s in option]) if option else "-"
        commit = ", ".join(sorted({s.commit for s in option + [e for _, e in pairs]})) or "-"
        lines.append(f"| {paired.name} | {paired.rule} | {' | '.join(cells)} | {machine} | {commit} |")
        commands += [figure.command for figure in (paired.option, *entries) if figure in FIGURES]
    return "\n".join(lines) + "\n\n```bash\n" + "\n".join(dict.fromkeys(commands)) + "\n```"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m research.options_table", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 where the table differs")
    args = parser.parse_args(argv)
    untraceable = [problem for figure in FIGURES for problem in problems(figure, ROOT)]
    for problem in untraceable:
        print(problem)
    path = ROOT / "docs" / "results.md"
    old = path.read_text()
    new = replace_between(old, "options", options_table(ROOT))
    if old != new and args.check:
        sys.stdout.writelines(difflib.unified_diff(old.splitlines(True), new.splitlines(True), str(path), f"{path} (rebuilt)"))
    elif old != new:
        path.write_text(new)
        print(f"rewrote the options table of {path.relative_to(ROOT)}")
    stale = len(untraceable) + int(old != new and args.check)
    if stale:
        print("\nthe options table differs from research/results/: run python -m research.options_table")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())

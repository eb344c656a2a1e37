"""The published results tables, rebuilt from the run folders in ``results/``.

    python -m benchmarks.table            # rewrite the tables in README.md and docs/results.md
    python -m benchmarks.table --check    # exit 1 (and show the difference) where a published table differs
    python -m benchmarks.table --print    # print every table

Each table sits between marker comments, ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``:
``readme`` in README.md (one row per task and budget), in docs/results.md ``side`` (the algorithms side by
side) and one per task (``hopper``, ``walker2d``, ``halfcheetah``, ``ant``, ``other``). Every figure is computed here from a run folder written by
``benchmarks.compare`` (``results/<run>/<env>/``): per job ``done_<algo>_seed<S>.json`` (settings,
timing, the machine and ``sb3_anq_commit``), ``config_<algo>_seed<S>.yml`` (the effective
hyperparameters: the zoo's ``config.yml`` of the run, or ``benchmarks.provenance``'s resolution of it)
and ``evaluations.csv`` (every evaluation). A seed's return is its last evaluation (10 deterministic
episodes) at or before the budget; a cell is the mean ± std over seeds (population std, as in
``benchmarks.compare``). A figure whose folder is not in the tree yet is shown as "not in results/
yet", never as a number from elsewhere. (The table of the options under measurement, ``options`` in
docs/results.md, is research's: ``python -m research.options_table``.)
"""

from __future__ import annotations

import argparse
import csv
import difflib
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.provenance import config_path, done_files, load_config
from benchmarks.published import published

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Figure:
    """One published figure: a configuration of one algorithm on one task at one budget, over seeds."""

    table: str  # the task table of docs/results.md it belongs to
    folder: str  # results/<run>/<env>, relative to the repository root
    steps: int
    what: str  # the configuration, in words
    labels: tuple[str, ...] = ("anq",)  # the job labels (compare's --algos / --variant) that ran it
    algo: str = "anq"  # the zoo algorithm, for the published column
    command: str = ""  # what made it
    readme: bool = True  # a row of the README's table

    @property
    def env(self) -> str:
        return Path(self.folder).name


# Run at 30c0eef as an acting rule of the benchmarks (ARSCorrected, under the label anq-ars), since then
# sb3-anq's elite_ars of 0.3.0a0, bit for bit (the same arithmetic), scoring ARS by the full return; that
# elite_ars is research.ars_offset.OffsetARS with its defaults today (the same trajectories).
ARS_300K = Figure("hopper", "results/hopper_ars_300k/Hopper-v4", 300_000,
                  "the 0.3.0a0 entry (elite_ars scoring ARS by the full return, 250,000-row memory)",
                  labels=("anq-ars",), readme=False,
                  command="python -m benchmarks.compare --envs Hopper-v4 --algos anq-ars --variant anq-ars=anq --hyperparams "
                          "\"anq-ars:policy_kwargs:dict(acting_rule='research.ars_offset.OffsetARS', "
                          "acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16))\" "
                          "--n-timesteps 300000 --seeds 0 1 2 3 4 5 6 7 8 9 --jobs 1 --out results/hopper_ars_300k")
# Run at a87bc38 as research's BaseReplayARS (the arm research/results/ judged), since then elite_ars with
# alive_bonus_offset -1, the Hopper entry: the same trajectories (docs/research/learning-redesign.md says how
# that was checked). Its run folder is research's; the command runs the same configuration today.
HOPPER_ENTRY_300K = dict(
    folder="research/results/hopper_ars_base_300k/Hopper-v4", steps=300_000, labels=("anq-ars-base",),
    what="the entry (elite_ars: the elite regression with an ARS correction, ARS scored without the survival "
         "bonus; 250,000-row memory)",
    command="python -m benchmarks.compare --envs Hopper-v4 --algos anq-ars-base --variant anq-ars-base=anq --hyperparams "
            "\"anq-ars-base:policy_kwargs:dict(acting_rule='research.ars_offset.BaseReplayARS', acting_rule_kwargs=dict("
            "elite_episodes=10, elite_neighbors=16, alive_bonus_offset=-1.0, noise_free_pairs=True))\" "
            "--n-timesteps 300000 --seeds 0 1 2 3 4 5 6 7 8 9 --jobs 2 --out research/results/hopper_ars_base_300k")
# Run as the research page's arm (label anq-ars) beside the elite rule's ten seeds; since then the Walker2d entry.
WALKER2D_ENTRY_300K = dict(
    folder="research/results/walker2d_ars_300k/Walker2d-v4", steps=300_000, labels=("anq-ars",),
    what="the entry (elite_ars, ARS scored without the survival bonus; normalised inputs)",
    command="python -m benchmarks.compare --envs Walker2d-v4 --algos anq anq-ars --variant anq-ars=anq --hyperparams "
            "\"anq-ars:policy_kwargs:dict(acting_rule='elite_ars', acting_rule_kwargs=dict(elite_episodes=10, "
            "elite_neighbors=16, alive_bonus_offset=-1.0))\" --n-timesteps 300000 --seeds 0 1 2 3 4 5 6 7 8 9 --jobs 2 "
            "--threads 1 --out research/results/walker2d_ars_300k")
WALKER2D_SIDE_COMMAND = ("python -m benchmarks.compare --envs Walker2d-v4 --algos anq ppo trpo --n-timesteps 300000 --seeds 0 1 2 "
                         "3 4 --jobs 2 --threads 1 --out results/walker2d_side_300k")
SMALL_TASKS_COMMAND = ("python -m benchmarks.compare --envs InvertedPendulum-v4 InvertedDoublePendulum-v4 Pendulum-v1 "
                       "MountainCarContinuous-v0 Reacher-v4 Swimmer-v4 --algos anq anq-bare anq-elite --variant anq-bare=anq "
                       "anq-elite=anq --conf anq-bare=paper --hyperparams \"anq-elite:policy_kwargs:dict(acting_rule='elite', "
                       "acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16))\" --n-timesteps 100000 --seeds 0 1 2 3 4 "
                       "--eval-freq 10000 --jobs 2 --threads 1 --out results/small_tasks_100k")


def _ip_candidate(label: str, out: str, rule: str = "elite_ars", extra: str = "", params: str = "",
                  seeds: str = "5 8 9", jobs: int = 2) -> str:
    """The command of a candidate for README command 1: ``label`` on InvertedPendulum-v4 at 20k with a phase every
    1,000 steps and ``rule`` with one ARS direction a batch (``extra``: more of its kwargs; ``params``: more -params)."""
    return (f"python -m benchmarks.compare --envs InvertedPendulum-v4 --algos {label} --variant {label}=anq "
            f"--hyperparams {label}:train_freq:1000 {params}\"{label}:policy_kwargs:dict(acting_rule='{rule}', "
            f"acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16, n_directions=1, top_directions=1{extra}))\" "
            f"--n-timesteps 20000 --seeds {seeds} --eval-freq 5000 --jobs {jobs} --threads 1 --out {out}")


FIGURES: tuple[Figure, ...] = (
    # Side by side (docs/results.md, "Side by side"): each algorithm with its own zoo entry, one machine kind.
    Figure("side", **HOPPER_ENTRY_300K),
    Figure("side", "results/hopper_ppo_trpo_300k/Hopper-v4", 300_000, "its RL Zoo entry", labels=("ppo",), algo="ppo",
           command="python -m benchmarks.compare --envs Hopper-v4 --algos ppo trpo --n-timesteps 300000 --seeds 0 1 2 3 4 "
                   "--jobs 2 --threads 1 --out results/hopper_ppo_trpo_300k"),
    Figure("side", "results/hopper_ppo_trpo_300k/Hopper-v4", 300_000, "its RL Zoo entry", labels=("trpo",), algo="trpo",
           command="(the same command)"),
    Figure("side", "results/hopper_sac_300k/Hopper-v4", 300_000,
           "its RL Zoo entry, for the training wall-clock the ANQ entry took on the same seed", labels=("sac",),
           algo="sac",
           command="python -m benchmarks.compare --envs Hopper-v4 --algos anq sac --match-wall-clock sac=anq "
                   "--n-timesteps 300000 --seeds 0 1 2 --jobs 1 --threads 1 --out results/hopper_sac_300k"),
    Figure("side", **WALKER2D_ENTRY_300K),
    Figure("side", "results/walker2d_side_300k/Walker2d-v4", 300_000, "its RL Zoo entry", labels=("ppo",), algo="ppo",
           command=WALKER2D_SIDE_COMMAND),
    Figure("side", "results/walker2d_side_300k/Walker2d-v4", 300_000, "its RL Zoo entry", labels=("trpo",), algo="trpo",
           command="(the same command)"),
    # The folder holds the SAC jobs; the entry's jobs whose wall-clock they were given are its ten seeds' 0-2.
    Figure("side", "results/walker2d_sac_300k/Walker2d-v4", 300_000,
           "its RL Zoo entry, for the training wall-clock the ANQ entry took on the same seed", labels=("sac",), algo="sac",
           command="python -m benchmarks.compare --envs Walker2d-v4 --algos anq-ars sac --variant anq-ars=anq --hyperparams "
                   "\"anq-ars:policy_kwargs:dict(acting_rule='elite_ars', acting_rule_kwargs=dict(elite_episodes=10, "
                   "elite_neighbors=16, alive_bonus_offset=-1.0))\" --match-wall-clock sac=anq-ars --n-timesteps 300000 "
                   "--seeds 0 1 2 --jobs 2 --threads 1 --out results/walker2d_sac_300k"),
    Figure("side", "results/halfcheetah_side_300k/HalfCheetah-v4", 300_000, "the entry (normalised inputs)",
           command="python -m benchmarks.compare --envs HalfCheetah-v4 --algos anq ppo trpo sac --match-wall-clock sac=anq "
                   "--n-timesteps 300000 --seeds 0 1 2 --jobs 2 --threads 1 --out results/halfcheetah_side_300k"),
    Figure("side", "results/halfcheetah_side_300k/HalfCheetah-v4", 300_000, "its RL Zoo entry", labels=("ppo",),
           algo="ppo", command="(the HalfCheetah entry's command)"),
    Figure("side", "results/halfcheetah_side_300k/HalfCheetah-v4", 300_000, "its RL Zoo entry", labels=("trpo",),
           algo="trpo", command="(the same command)"),
    Figure("side", "results/halfcheetah_side_300k/HalfCheetah-v4", 300_000,
           "its RL Zoo entry, for the training wall-clock the ANQ entry took on the same seed", labels=("sac",),
           algo="sac", command="(the same command)"),
    Figure("hopper", readme=False, **HOPPER_ENTRY_300K),
    # The entry as it runs today: after the 250,000-row ring first wraps (250k steps) a run can differ from
    # the same seed at a87bc38 (docs/research/learning-redesign.md); these runs set SAC's wall-clock.
    Figure("hopper", "results/hopper_sac_300k/Hopper-v4", 300_000,
           "the entry, as it runs at 2a548a8 (the runs whose training wall-clock SAC was given)", readme=False,
           command="(the SAC row's command, docs/results.md, \"Side by side\")"),
    ARS_300K,
    Figure("hopper", "results/hopper_300k/Hopper-v4", 300_000, "the elite rule, the 0.2.0 entry (250,000-row memory)",
           labels=("anq", "anq-m250"), readme=False,
           command="python -m benchmarks.compare --envs Hopper-v4 --algos anq --n-timesteps 300000 "
                   "--seeds 0 1 2 3 4 5 6 7 8 9"),
    Figure("hopper", "results/hopper_entry_1m/Hopper-v4", 1_000_000,
           "the entry (elite_ars, ARS scored without the survival bonus; 250,000-row memory)",
           command="python -m benchmarks.compare --envs Hopper-v4 --algos anq --n-timesteps 1000000 --eval-freq 50000 "
                   "--seeds 0 1 2 3 4 --jobs 2 --threads 1 --out results/hopper_entry_1m"),
    Figure("hopper", "results/hopper_1m/Hopper-v4", 1_000_000, "the elite rule, the 0.2.0 entry (250,000-row memory)",
           labels=("anq", "anq-m250"), readme=False,
           command="python -m benchmarks.compare --envs Hopper-v4 --algos anq --n-timesteps 1000000 --seeds 0 1 2"),
    Figure("walker2d", readme=False, **WALKER2D_ENTRY_300K),
    Figure("walker2d", "results/walker2d_side_300k/Walker2d-v4", 300_000,
           "the elite rule, the entry before 0.3.0 (elite, normalised inputs)", readme=False,
           command="(the PPO and TRPO rows' command, docs/results.md, \"Side by side\")"),
    Figure("walker2d", "results/walker2d_300k/Walker2d-v4", 300_000, "the elite rule, the entry before 0.3.0 (elite, normalised inputs)",
           readme=False, command="python -m benchmarks.compare --envs Walker2d-v4 --algos anq ppo --n-timesteps 300000 "
                                 "--seeds 0 1 2 --jobs 2"),
    Figure("walker2d", "results/walker2d_300k/Walker2d-v4", 300_000, "its RL Zoo entry", labels=("ppo",),
           algo="ppo", readme=False, command="(the same command)"),
    Figure("walker2d", "results/walker2d_1m/Walker2d-v4", 1_000_000, "the elite rule, the entry before 0.3.0 (elite, normalised inputs)",
           command="python -m benchmarks.compare --envs Walker2d-v4 Ant-v4 --algos anq --n-timesteps 1000000 "
                   "--seeds 0 1 2"),
    Figure("halfcheetah", "results/halfcheetah_side_300k/HalfCheetah-v4", 300_000, "the entry (normalised inputs)",
           readme=False, command="(the side-by-side table's command)"),
    Figure("halfcheetah", "results/halfcheetah_1m/HalfCheetah-v4", 1_000_000, "the entry (normalised inputs)",
           command="python -m benchmarks.compare --envs HalfCheetah-v4 --algos anq --n-timesteps 1000000 --seeds 0 1 2 "
                   "--eval-freq 50000 --fraction 0.3 --jobs 3"),
    Figure("ant", "results/ant_300k/Ant-v4", 300_000, "the entry (elite, normalised inputs)",
           labels=("anq", "anq-elite-lwr16"),
           command="python -m benchmarks.compare --envs Ant-v4 --algos anq --n-timesteps 300000 --seeds 0 1 2"),
    Figure("ant", "results/ant_1m/Ant-v4", 1_000_000, "the entry (elite, normalised inputs)",
           command="python -m benchmarks.compare --envs Walker2d-v4 Ant-v4 --algos anq --n-timesteps 1000000 "
                   "--seeds 0 1 2"),
    # The other tasks: one seed each, the entry of today's anq.yml (run under a --variant label where the
    # entry was changed to those settings afterwards).
    Figure("other", "results/other_tasks/Swimmer-v4", 300_000, "the entry (gamma 0.9999)", labels=("anq-g9999",),
           readme=False, command="python -m benchmarks.compare --envs Swimmer-v4 InvertedDoublePendulum-v4 Reacher-v4 "
                                 "--algos anq --n-timesteps 300000 --seeds 0"),
    Figure("other", "results/other_tasks/InvertedDoublePendulum-v4", 300_000, "the tuned settings, the entry before 0.3.0",
           readme=False, command="(the same command)"),
    Figure("other", "results/other_tasks/Reacher-v4", 300_000, "the entry (small-scale preset)",
           labels=("anq-small",), readme=False, command="(the same command)"),
    Figure("other", "results/other_tasks/Humanoid-v4", 100_000, "the entry (small-scale preset)",
           labels=("anq-small",), readme=False,
           command="python -m benchmarks.compare --envs Humanoid-v4 MountainCarContinuous-v0 --algos anq "
                   "--n-timesteps 100000 --seeds 0"),
    Figure("other", "results/other_tasks/MountainCarContinuous-v0", 100_000, "the entry (small-scale preset)",
           readme=False, command="(the same command)"),
    *(Figure("other", "results/small_tasks_100k/InvertedDoublePendulum-v4", 100_000, what, labels=(label,), readme=False,
             command=command)
      for label, what, command in (
          ("anq", "the entry before 0.3.0 (tuned settings, normalised inputs), against the bare configuration and "
                  "the elite rule",
           SMALL_TASKS_COMMAND.replace("--envs InvertedPendulum-v4 InvertedDoublePendulum-v4 Pendulum-v1 "
                                       "MountainCarContinuous-v0 Reacher-v4 Swimmer-v4",
                                       "--envs InvertedDoublePendulum-v4")),
          ("anq-bare", "the bare configuration (ANQ()'s defaults, the paper's settings: --conf anq-bare=paper), "
                       "the entry since",
           "(the same command)"),
          ("anq-elite", "the entry with the elite rule", "(the same command)"))),
    # Run as the second candidate (label anq-ip-ars) against the preset's ten seeds; since then the entry.
    Figure("other", "results/ip_ars_20k/InvertedPendulum-v4", 20_000,
           "the entry (elite_ars, one ARS direction a batch, a phase every 1,000 steps)", labels=("anq-ip-ars",),
           command=_ip_candidate("anq-ip-ars", "results/ip_ars_20k", seeds="0 1 2 3 4 5 6 7 8 9")),
    # Run at 5cc97b0, where this candidate was InvertedPendulum's entry; not kept by its rule (docs/results.md).
    Figure("other", "results/first_run_invertedpendulum/InvertedPendulum-v4", 20_000,
           "a candidate entry for README command 1 (elite_ars, one ARS direction a batch, a phase every "
           "1,000 steps), not kept", readme=False,
           command="python -m benchmarks.compare --envs InvertedPendulum-v4 --algos anq --n-timesteps 20000 --seeds 0 1 2 3 4 "
                   "5 6 7 8 9 --jobs 1 --threads 1 --eval-freq 5000 --out results/first_run_invertedpendulum"),
    Figure("other", "results/first_run_ip_screen/InvertedPendulum-v4", 20_000,
           "a second candidate for README command 1 (the first on elite_ars with noise-free pairs and the base "
           "actions replayed), a screen, not passed", labels=("anq-ip-ars",), readme=False,
           command=_ip_candidate("anq-ip-ars", "results/first_run_ip_screen")),
    Figure("other", "results/ip_decay_screen/InvertedPendulum-v4", 20_000,
           "a third candidate for README command 1 (the second with the noise decayed to 0), a screen, not passed",
           labels=("anq-ip-ars-decay",), readme=False,
           command=_ip_candidate("anq-ip-ars-decay", "results/ip_decay_screen",
                                 params="anq-ip-ars-decay:noise_std_final:0.0 ")),
    *(Figure("other", "results/ip_step_screen/InvertedPendulum-v4", 20_000,
             f"a {nth} candidate for README command 1 (the second with an ARS step of {step}), a screen, not passed",
             labels=(label,), readme=False, command=command)
      for nth, step, label, command in (
          ("fourth", "0.02", "anq-ip-ars-a02",
           "python -m benchmarks.compare --envs InvertedPendulum-v4 --algos anq-ip-ars-a02 anq-ip-ars-a04 --variant "
           "anq-ip-ars-a02=anq anq-ip-ars-a04=anq --hyperparams anq-ip-ars-a02:train_freq:1000 \"anq-ip-ars-a02:policy_kwargs:"
           "dict(acting_rule='elite_ars', acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16, n_directions=1, "
           "top_directions=1, step_size=0.02))\" anq-ip-ars-a04:train_freq:1000 \"anq-ip-ars-a04:policy_kwargs:dict("
           "acting_rule='elite_ars', acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16, n_directions=1, "
           "top_directions=1, step_size=0.04))\" --n-timesteps 20000 --seeds 5 8 9 --eval-freq 5000 --jobs 1 --threads 1 "
           "--out results/ip_step_screen"),
          ("fifth", "0.04", "anq-ip-ars-a04", "(the same command)"))),
    Figure("other", "results/ip_best_screen/InvertedPendulum-v4", 20_000,
           "a sixth candidate for README command 1 (the second with the deterministic policy on the best batch's "
           "correction, research.ars_offset.BestCorrectionARS), a screen, not passed", labels=("anq-ip-ars-best",),
           readme=False,
           command=_ip_candidate("anq-ip-ars-best", "results/ip_best_screen", rule="research.ars_offset.BestCorrectionARS")),
    Figure("other", "results/ip_entry_20k/InvertedPendulum-v4", 20_000, "the entry before 0.3.0 (the small-scale preset), ten seeds",
           readme=False,
           command="python -m benchmarks.compare --envs InvertedPendulum-v4 --algos anq --n-timesteps 20000 --seeds 0 1 2 3 4 "
                   "5 6 7 8 9 --eval-freq 5000 --jobs 2 --threads 1 --out results/ip_entry_20k"),
    Figure("other", "results/ip_best_a02_screen/InvertedPendulum-v4", 20_000,
           "a seventh candidate for README command 1 (the sixth with an ARS step of 0.02), a screen, not passed",
           labels=("anq-ip-ars-best-a02",), readme=False,
           command=_ip_candidate("anq-ip-ars-best-a02", "results/ip_best_a02_screen",
                                 rule="research.ars_offset.BestCorrectionARS", extra=", step_size=0.02", jobs=1)),
)

PENDING = "not in results/ yet"


@dataclass
class Seed:
    label: str
    seed: int
    final: float
    best: float
    train_seconds: float
    timesteps: int  # env steps trained (fewer than the budget where a wall-clock budget stopped it)
    cpu: str
    commit: str
    config: dict


def _steps(n: int) -> str:
    return f"{n // 1_000_000}M" if n % 1_000_000 == 0 else f"{n // 1000}k"


def _cpu(done: dict) -> str:
    """A short CPU name: the model without trade marks, frequency or 'Processor'."""
    model = ((done.get("machine") or {}).get("cpu") or {}).get("model") or "not recorded"
    model = re.sub(r"\((R|TM)\)|\bProcessor\b|\bCPU\b|@.*$", "", model)
    return " ".join(model.split())


def _commit(done: dict) -> str:
    """The short commit a job ran at; ``+dirty`` stays visible (uncommitted changes: not traceable)."""
    commit = (done.get("machine") or {}).get("sb3_anq_commit")
    if not commit:
        return "not recorded"
    return commit[:7] + ("+dirty" if commit.endswith("+dirty") else "")


def load_seeds(figure: Figure, root: Path | None = None) -> list[Seed] | None:
    """Every seed of a figure, or None when its folder is not in the tree."""
    folder = (root or ROOT) / figure.folder
    if not (folder / "evaluations.csv").exists():
        return None
    with open(folder / "evaluations.csv") as f:
        rows = list(csv.DictReader(f))
    seeds = []
    for label, seed, path in done_files(folder):
        if label not in figure.labels:
            continue
        done = json.loads(path.read_text())
        curve = sorted((int(r["timestep"]), float(r["mean_return"])) for r in rows
                       if r["algo"] == label and int(r["seed"]) == seed and int(r["timestep"]) <= figure.steps)
        if not curve:
            raise ValueError(f"{folder}: {label} seed {seed} has no evaluation up to {figure.steps} steps")
        config = config_path(folder, label, seed)
        seeds.append(Seed(label, seed, curve[-1][1], max(v for _, v in curve), done["summary"]["train_seconds"],
                          min(int(done["summary"]["timesteps"]), figure.steps), _cpu(done), _commit(done),
                          load_config(config) if config.exists() else {}))
    return sorted(seeds, key=lambda s: s.seed)


def problems(figure: Figure, root: Path | None = None) -> list[str]:
    """What makes a figure untraceable: a seed without a commit or hyperparameters, or seeds that differ in them."""
    seeds = load_seeds(figure, root)
    if seeds is None:
        return []
    found = [f"{figure.folder}: {s.label} seed {s.seed} records no commit" for s in seeds if s.commit == "not recorded"]
    found += [f"{figure.folder}: {s.label} seed {s.seed} ran with uncommitted changes" for s in seeds
              if s.commit.endswith("+dirty")]
    found += [f"{figure.folder}: {s.label} seed {s.seed} has no config_{s.label}_seed{s.seed}.yml" for s in seeds
              if not s.config]
    configs = {json.dumps(s.config, sort_keys=True, default=str) for s in seeds if s.config}
    if len(configs) > 1:
        found.append(f"{figure.folder}: the seeds of {figure.labels} ran with different hyperparameters")
    return found


def _mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.0f} ± {np.std(values):.0f}" if len(values) > 1 else f"{values[0]:.0f}"


def _counted(values: list[str]) -> str:
    counts: dict[str, int] = {}
    for value in values:
        counts[value] = counts.get(value, 0) + 1
    return ", ".join(f"{value} ×{n}" if len(counts) > 1 else value for value, n in counts.items())


def cells(figure: Figure, root: Path | None = None) -> dict[str, str]:
    """The figure's table cells (every one "not in results/ yet" while its folder is missing)."""
    seeds = load_seeds(figure, root)
    if seeds is None:
        return {**dict.fromkeys(("n", "per_seed", "best", "minutes", "steps", "machine", "commit"), "-"), "mean": PENDING}
    if not seeds:
        raise ValueError(f"{figure.folder}: no job labelled {figure.labels}")
    finals = [s.final for s in seeds]
    minutes = [s.train_seconds / 60 for s in seeds]
    return {
        "mean": _mean_std(finals),
        "n": str(len(seeds)),
        "per_seed": " / ".join(f"{v:.0f}" for v in finals),
        "best": _mean_std([s.best for s in seeds]),
        "minutes": f"{min(minutes):.0f}" if round(min(minutes)) == round(max(minutes))
        else f"{min(minutes):.0f}-{max(minutes):.0f}",
        "steps": _steps_range([s.timesteps for s in seeds]),
        "machine": _counted([s.cpu for s in seeds]),
        "commit": ", ".join(sorted({s.commit for s in seeds})),
    }


def _steps_range(values: list[int]) -> str:
    """Env steps trained over seeds: ``300k``, or ``31k-42k`` where they differ."""
    low, high = min(values), max(values)
    return _steps(low) if low == high else f"{round(low, -3) // 1000}k-{round(high, -3) // 1000}k"


#: How a zoo algorithm is named in the tables.
ALGO_NAMES = {"anq": "ANQ", "ppo": "PPO", "trpo": "TRPO", "sac": "SAC", "td3": "TD3", "a2c": "A2C", "ars": "ARS"}


def _name(figure: Figure) -> str:
    return f"{ALGO_NAMES.get(figure.algo, figure.algo.upper())}, {figure.what}"


def readme_table(root: Path | None = None) -> str:
    lines = ["| task | steps | configuration | return, mean ± std | seeds | machine (2 cores) | commit | "
             "published RL Zoo, 1M |",
             "|---|---:|---|---:|---:|---|---|---|"]
    for figure in FIGURES:
        if not figure.readme:
            continue
        c = cells(figure, root)
        reference = (", ".join(f"{a.upper()} {published(figure.env, a).split(' ')[0]}" for a in ("ppo", "trpo", "a2c")
                               if published(figure.env, a) != "-") if figure.algo == "anq" else "") or "-"
        name = f"**{c['mean']}**" if figure.algo == "anq" and c["mean"] != PENDING else c["mean"]
        lines.append(f"| {figure.env} | {_steps(figure.steps)} | {_name(figure)} | {name} | {c['n']} | {c['machine']} "
                     f"| {c['commit']} | {reference} |")
    return "\n".join(lines)


def task_table(table: str, root: Path | None = None) -> str:
    first = "| task " if table == "other" else ""
    lines = [first + "| steps | configuration | return, mean ± std | per seed | best evaluation | seeds | training min "
             "| machine | commit | run folder |",
             ("|---" if first else "") + "|---:|---|---:|---|---:|---:|---:|---|---|---|"]
    commands = []
    for figure in FIGURES:
        if figure.table != table:
            continue
        c = cells(figure, root)
        lines.append((f"| {figure.env} " if first else "") + f"| {_steps(figure.steps)} | {_name(figure)} | {c['mean']} "
                     f"| {c['per_seed']} | {c['best']} | {c['n']} | {c['minutes']} | {c['machine']} | {c['commit']} "
                     f"| `{figure.folder}` |")
        if figure.command and not figure.command.startswith("("):
            commands.append(figure.command)
    return "\n".join(lines) + "\n\n```bash\n" + "\n".join(dict.fromkeys(commands)) + "\n```"


def side_table(root: Path | None = None) -> str:
    """The algorithms side by side (``table="side"``): per task and budget, ANQ's entry beside PPO, TRPO and SAC,
    each with the env steps it trained (fewer where it ran at another's wall-clock) and its training minutes."""
    lines = ["| task | budget | algorithm, configuration | return, mean ± std | per seed | seeds | env steps trained "
             "| training min | machine | commit | run folder |", "|---|---:|---|---:|---|---:|---:|---:|---|---|---|"]
    commands = []
    for figure in FIGURES:
        if figure.table != "side":
            continue
        c = cells(figure, root)
        name = f"**{c['mean']}**" if figure.algo == "anq" and c["mean"] != PENDING else c["mean"]
        lines.append(f"| {figure.env} | {_steps(figure.steps)} | {_name(figure)} | {name} | {c['per_seed']} | {c['n']} "
                     f"| {c['steps']} | {c['minutes']} | {c['machine']} | {c['commit']} | `{figure.folder}` |")
        if figure.command and not figure.command.startswith("("):
            commands.append(figure.command)
    return "\n".join(lines) + "\n\n```bash\n" + "\n".join(dict.fromkeys(commands)) + "\n```"


def tables(root: Path | None = None) -> dict[str, str]:
    """{marker name: table text} for every marker this script fills."""
    built = {"readme": readme_table(root)}
    for figure in FIGURES:
        built.setdefault(figure.table, side_table(root) if figure.table == "side" else task_table(figure.table, root))
    return built


FILES = {"readme": "README.md"}  # every other table: docs/results.md


def replace_between(text: str, name: str, body: str) -> str:
    begin, end = f"<!-- table:{name} -->", f"<!-- /table:{name} -->"
    pattern = re.compile(re.escape(begin) + r"\n.*?" + re.escape(end), flags=re.S)
    if not pattern.search(text):
        raise ValueError(f"no {begin} ... {end} markers")
    return pattern.sub(lambda _: f"{begin}\n{body}\n{end}", text)


def rebuilt(root: Path | None = None) -> dict[Path, tuple[str, str]]:
    """{file: (its text now, its text with every table rebuilt)}."""
    out: dict[Path, tuple[str, str]] = {}
    for name, body in tables(root).items():
        path = (root or ROOT) / FILES.get(name, "docs/results.md")
        old = out[path][0] if path in out else path.read_text()
        new = out[path][1] if path in out else old
        out[path] = (old, replace_between(new, name, body))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.table", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 where a table differs")
    parser.add_argument("--print", action="store_true", help="print the tables, change nothing")
    args = parser.parse_args(argv)
    if args.print:
        for name, body in tables().items():
            print(f"<!-- table:{name} -->\n{body}\n")
        return 0
    untraceable = [problem for figure in FIGURES for problem in problems(figure)]
    for problem in untraceable:
        print(problem)
    stale = len(untraceable)
    for path, (old, new) in rebuilt().items():
        if old == new:
            continue
        if args.check:
            stale += 1
            sys.stdout.writelines(difflib.unified_diff(old.splitlines(True), new.splitlines(True), str(path),
                                                       f"{path} (rebuilt)"))
        else:
            path.write_text(new)
            print(f"rewrote the tables of {path.relative_to(ROOT)}")
    if stale:
        print(f"\n{stale} file(s) publish figures that differ from results/: run python -m benchmarks.table")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())

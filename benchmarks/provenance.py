"""The effective hyperparameters of a recorded run, for run folders that lack the zoo's ``config.yml``.

    python -m benchmarks.provenance results/hopper_1m/Hopper-v4            # write config_<algo>_seed<S>.yml
    python -m benchmarks.provenance results/hopper_1m/Hopper-v4 --print    # only show them

A run folder written by ``benchmarks.compare`` holds, per job, ``done_<algo>_seed<S>.json`` (its settings
and the ``machine`` it ran on, with ``sb3_anq_commit``) and ``config_<algo>_seed<S>.yml`` (the zoo's own
``config.yml`` of that run: the entry, with ``-params`` applied, keys sorted). Runs recorded before
``benchmarks.compare`` copied that file get one resolved the way the zoo resolves it: the env's entry
of ``hyperparams/anq.yml`` at the run's commit (``git show COMMIT:hyperparams/anq.yml``; for other
algorithms the installed RL Zoo's file, whose version the done json records), else its ``default``,
updated with the job's ``-params`` (each value evaluated as the zoo's ``StoreDict`` does). The
resolved file is written in the zoo's format with a first comment line saying where it came from.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
from collections import OrderedDict
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
DONE = re.compile(r"done_(?P<algo>.+)_seed(?P<seed>\d+)\.json$")


def done_files(folder: Path) -> list[tuple[str, int, Path]]:
    """``[(algo label, seed, done json)]`` of a run folder, sorted by label and seed."""
    found = []
    for path in folder.glob("done_*_seed*.json"):
        match = DONE.match(path.name)
        if match:
            found.append((match["algo"], int(match["seed"]), path))
    return sorted(found, key=lambda item: (item[0], item[1]))


def config_path(folder: Path, algo: str, seed: int) -> Path:
    return folder / f"config_{algo}_seed{seed}.yml"


def load_config(path: Path) -> dict:
    """A zoo ``config.yml`` (an ``OrderedDict`` in PyYAML's python tag) or a plain mapping, as a dict."""
    return dict(yaml.load(path.read_text(), Loader=yaml.UnsafeLoader))  # files this project wrote


def dump_config(hyperparams: dict, comment: str | None = None) -> str:
    """The zoo's format: ``OrderedDict`` of the sorted keys (what ``ExperimentManager`` saves)."""
    text = yaml.dump(OrderedDict((key, hyperparams[key]) for key in sorted(hyperparams)))
    return (f"# {comment}\n" if comment else "") + text


def zoo_file(zoo_algo: str, commit: str | None) -> tuple[dict, str]:
    """The hyperparameter file a job read: sb3-anq's at its commit, another algo's from the installed zoo."""
    if zoo_algo == "anq":
        if not commit:
            raise ValueError("an anq run without a recorded commit cannot be resolved")
        commit = commit.removesuffix("+dirty")
        text = subprocess.run(["git", "show", f"{commit}:hyperparams/anq.yml"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout
        return yaml.safe_load(text), f"hyperparams/anq.yml at {commit[:7]}"
    import rl_zoo3

    path = Path(rl_zoo3.__file__).parent / "hyperparams" / f"{zoo_algo}.yml"
    return yaml.safe_load(path.read_text()), f"rl_zoo3 {rl_zoo3.__version__} hyperparams/{zoo_algo}.yml"


def parse_params(params: list[str]) -> dict:
    """The zoo's ``-params key:value`` (``rl_zoo3.utils.StoreDict``: the value is Python)."""
    parsed = {}
    for item in params:
        key, _, value = item.partition(":")
        parsed[key] = eval(value)  # noqa: S307 - the zoo evaluates these the same way
    return parsed


def resolve(done: dict, env: str, zoo_algo: str) -> tuple[dict, str]:
    """``(hyperparameters, where they came from)`` of one recorded job."""
    if done["settings"].get("conf"):
        raise ValueError("runs with -conf are not resolved here (the preset is in sb3_anq.zoo at that commit)")
    commit = (done.get("machine") or {}).get("sb3_anq_commit")
    entries, source = zoo_file(zoo_algo, commit)
    name = env if env in entries else "default"
    hyperparams = dict(entries[name])
    params = done["settings"].get("params") or []
    hyperparams.update(parse_params(params))
    extra = f" + -params {' '.join(params)}" if params else ""
    return hyperparams, f"resolved: {source}, entry {name}{extra} (the run's zoo config.yml was not kept)"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.provenance", description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", type=Path, help="run folders (results/<name>/<env>)")
    parser.add_argument("--print", action="store_true", help="show the hyperparameters, write nothing")
    args = parser.parse_args(argv)
    for folder in args.folders:
        env = folder.name
        for algo, seed, path in done_files(folder):
            target = config_path(folder, algo, seed)
            if target.exists() and not args.print:
                continue
            done = json.loads(path.read_text())
            hyperparams, source = resolve(done, env, done["settings"].get("zoo_algo", algo))
            text = dump_config(hyperparams, source)
            if args.print:
                print(f"== {target}\n{text}")
            else:
                target.write_text(text)
                print(f"wrote {target} ({source})")


if __name__ == "__main__":
    main()

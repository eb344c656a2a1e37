"""Threads on a busy machine: the same zoo training run alone and beside busy single-threaded processes.

    python -m benchmarks.threads                                  # 2 busy loops, every setting, 2 repeats
    python -m benchmarks.threads --busy 2 --repeats 3 --out results/threads_invertedpendulum.txt
    python -m benchmarks.threads --trees . /tmp/sb3-anq-old    # this tree against another (git archive)

Each setting runs one job (``rl_zoo3.train --algo anq`` on InvertedPendulum-v4, a learning phase every
1,000 steps: the per-step searches of acting and the phases' encoder updates, index builds and
all-row searches) as a subprocess, timed whole, first with nothing of its own beside it and then
beside ``--busy`` processes that each spin one core in a Python loop, alternately, ``--repeats`` times;
the table gives the median of each and their ratio. On a machine with ``c`` cores and ``L`` other
runnable processes (sampled before the run), a job that takes its fair share of the cores slows down by at most
``max(1, (L + 1 + busy) / c) / max(1, (L + 1) / c)``, the "fair" column; a job whose OpenMP threads
spin at barriers while their siblings wait for a core slows down far more. The machine is seldom
idle when this runs: both halves of a ratio are measured in the same run, under the same outside
load, which the output records (the load average and the other runnable processes before the run).

The settings:

- ``default``: no thread variable set, no ``--num-threads``: since sb3-anq 0.3.0 the zoo plugin runs torch
  and FAISS on one thread (``sb3_anq.zoo.registration.set_threads``); before, each started one thread per
  core (compare the trees with ``--trees``); OpenBLAS starts one a core either way;
- ``default, --num-threads 1``: the zoo's option: torch and FAISS single-threaded, OpenBLAS as above;
- ``OMP_NUM_THREADS=1``: every OpenMP and BLAS pool single-threaded (the harness's ``--threads 1``).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

SETTINGS: dict[str, tuple[dict[str, str], list[str]]] = {
    "default": ({}, []),
    "default, --num-threads 1": ({}, ["--num-threads", "1"]),
    "OMP_NUM_THREADS=1": ({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}, []),
}
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
BUSY_LOOP = "while True: pass"


def job_command(n_timesteps: int, seed: int, log_dir: str, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "rl_zoo3.train", "--algo", "anq", "--env", "InvertedPendulum-v4",
            "-n", str(n_timesteps), "--seed", str(seed), "--log-interval", "-1", "--eval-episodes", "0",
            "-f", log_dir, "-params", "train_freq:1000", *extra]


def run_job(setting: str, tree: str, n_timesteps: int, seed: int) -> float:
    """Wall-clock seconds of one job importing sb3_anq from ``tree``, the whole process (start-up, training, saving)."""
    variables, extra = SETTINGS[setting]
    env = {name: value for name, value in os.environ.items() if name not in THREAD_VARIABLES}
    env.update(variables, PYTHONPATH=os.path.abspath(tree))
    with tempfile.TemporaryDirectory() as log_dir:
        start = time.perf_counter()
        result = subprocess.run(job_command(n_timesteps, seed, log_dir, extra), env=env, capture_output=True, text=True,
                                cwd=tree)
        seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"the job under {setting!r} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    return seconds


def start_busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(n)]


def stop(processes: list[subprocess.Popen]) -> None:
    for process in processes:
        process.kill()
        process.wait()


def outside_load(seconds: float = 2.0) -> tuple[str, float]:
    """The load average, and how many other processes were runnable on average over ``seconds`` (sampled)."""
    samples = []
    for _ in range(20):
        with open("/proc/stat") as stat:
            running = next(int(line.split()[1]) for line in stat if line.startswith("procs_running"))
        samples.append(running - 1)  # this process, reading
        time.sleep(seconds / 20)
    with open("/proc/loadavg") as loadavg:
        return loadavg.read().strip(), statistics.mean(samples)


def tree_commit(tree: str) -> str:
    """The tree's commit (``git describe --always --dirty``), or what its COMMIT file says (a ``git archive`` export)."""
    marker = os.path.join(tree, "COMMIT")
    if os.path.isfile(marker):
        return open(marker).read().strip()
    result = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=tree, capture_output=True, text=True)
    return result.stdout.strip() if result.returncode == 0 else "unknown"


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--busy", type=int, default=2, help="busy single-threaded processes beside the job")
    parser.add_argument("--repeats", type=int, default=2, help="alone/beside pairs per setting (the median is kept)")
    parser.add_argument("--n-timesteps", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--trees", nargs="+", default=["."], help="source trees the jobs import sb3_anq from")
    parser.add_argument("--out", help="also write the output to this file")
    args = parser.parse_args(argv)

    cores = os.cpu_count() or 1
    load_text, outside = outside_load()
    lines = [
        f"# python -m benchmarks.threads {' '.join(argv if argv is not None else sys.argv[1:])}",
        f"# {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC; trees: "
        + ", ".join(f"{tree} (sb3-anq {tree_commit(tree)})" for tree in args.trees),
        f"# {cpu_name()}, {cores} cores; before the run: load average {load_text}, "
        f"{outside:.1f} other processes runnable on average",
        f"# job: python {' '.join(job_command(args.n_timesteps, args.seed, 'DIR', [])[1:])}",
    ]
    others = outside
    fair = max(1.0, (others + 1 + args.busy) / cores) / max(1.0, (others + 1) / cores)
    print("\n".join(lines), flush=True)
    rows = []
    for tree in args.trees:
        for setting in args.settings:
            alone, beside = [], []
            for _ in range(args.repeats):
                alone.append(run_job(setting, tree, args.n_timesteps, args.seed))
                busy = start_busy(args.busy)
                try:
                    beside.append(run_job(setting, tree, args.n_timesteps, args.seed))
                finally:
                    stop(busy)
                print(f"#   {tree}, {setting}: alone {alone[-1]:.1f} s, beside {args.busy} busy {beside[-1]:.1f} s", flush=True)
            a, b = statistics.median(alone), statistics.median(beside)
            rows.append(f"| {tree_commit(tree)} | {setting} | {a:.1f} | {b:.1f} | {b / a:.2f}x | {fair:.2f}x |")
    table = [f"| sb3-anq | setting | alone (s) | beside {args.busy} busy (s) | ratio | fair |",
             "|---|---|---:|---:|---:|---:|", *rows]
    print("\n".join(table))
    if args.out:
        with open(args.out, "w") as file:
            file.write("\n".join([*lines, "", *table, ""]))


if __name__ == "__main__":
    main()

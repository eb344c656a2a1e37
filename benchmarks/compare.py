"""ANQ against the RL Zoo's algorithms, side by side: every job through ``rl_zoo3.train``.

    python -m benchmarks.compare --envs Hopper-v4 HalfCheetah-v4 --algos ppo trpo anq sac \\
        --n-timesteps 200000 --seeds 0 1 2 --match-wall-clock sac=anq

For every (env, algo, seed) this runs ``python -m rl_zoo3.train --algo ALGO --env ENV -n N --seed S
--eval-freq F --eval-episodes 10 --n-eval-envs 1`` with the algorithm's own zoo hyperparameters (the
zoo's file; its ``default`` entry where the env has none, which the table says), through
``benchmarks.zoo_job``, which adds only wall-clock bookkeeping (training time excluding
evaluation) and the optional time budget. Same evaluation protocol for every algorithm: the zoo's
``EvalCallback`` on a separate eval env, deterministic actions.

Scheduling: up to ``--jobs`` jobs at once (default: the number of cores), each with one thread. A
job that fails is reported (its log is kept) and the others go on. Finished jobs are recorded in
``<runs>/<env>/<algo>/seed<S>/done.json`` with the settings they ran with: running the same command
again skips them, so a sweep that was interrupted resumes where it stopped (a job that was
interrupted is moved aside and run again; a job whose settings changed is moved aside and rerun). A
running job holds a lock on its folder (``running.lock``, held by the harness and by the job's own
process): a second harness on the same ``--runs`` leaves it alone and reports it as running elsewhere.

Which machine made a number: ``done.json`` also records, under ``machine``, what the job ran on,
measured in the job's own environment just before it starts (``machine_info``): the CPU model and
flags, the SIMD paths numpy, torch and FAISS chose, the thread settings (OMP_NUM_THREADS,
MKL_NUM_THREADS, torch's and FAISS's thread counts, the zoo's ``--num-threads``) and the versions of
python, numpy, torch, faiss, stable-baselines3, rl_zoo3, gymnasium, mujoco and sb3-anq (and its git
commit). The summary lists the machines and which jobs ran on each. Runs are deterministic on one
machine, not across CPUs (floating-point kernels differ, RL amplifies the differences): a single
seed's curve is a sample, and only means over seeds compare across machines. Every table cell over
seeds is ``mean ± std [min, max]``.

Equal wall-clock: ``--time-budget SECONDS`` gives every algorithm the same training wall-clock
(``--n-timesteps`` stays the cap); ``--match-wall-clock sac=anq`` gives each SAC job the training
wall-clock that ANQ took on the same env and seed (SAC jobs then wait for those ANQ jobs).

Writes per env, under ``--out``: ``<env>/evaluations.csv`` (every evaluation: algo, seed, timestep,
training seconds, mean and std return), ``<env>/summary.md`` (the table) and
``<env>/curves_steps.png`` / ``<env>/curves_wallclock.png`` (mean over seeds, shaded +- std), and per
finished job ``<env>/done_<label>_seed<S>.json`` (its record, with the commit) and
``<env>/config_<label>_seed<S>.yml`` (the zoo's ``config.yml`` of the run: its effective
hyperparameters), which ``benchmarks.table`` reads.
``--report-only`` rebuilds those from the runs without training. ``--variant anq-tf5k=anq`` with
``--hyperparams anq-tf5k:train_freq:5000`` runs a second configuration of one zoo algo under its
own label (an ablation column).
"""

from __future__ import annotations

import argparse
import csv
import fcntl
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from benchmarks.published import published


@dataclass
class Job:
    env: str
    algo: str
    seed: int
    run_dir: Path
    settings: dict
    zoo_algo: str = ""  # the zoo's --algo; differs from ``algo`` (the label) for a --variant
    wait_for: "Job | None" = None  # equal wall-clock: the job whose training time is this one's budget
    status: str = "pending"  # pending, running, done, failed, skipped, elsewhere (running in another harness)
    message: str = ""
    process: "subprocess.Popen | None" = field(default=None, repr=False)
    time_budget_used: float | None = None  # the wall-clock budget it ran under (None: none)
    machine: dict | None = None  # what it ran on (machine_info), recorded in done.json
    started: float = 0.0
    lock: "IO[str] | None" = field(default=None, repr=False)  # held while it runs (``lock_run``)

    @property
    def name(self) -> str:
        return f"{self.algo} {self.env} seed {self.seed}"

    @property
    def timing_file(self) -> Path:
        return self.run_dir / "timing.csv"

    @property
    def done_file(self) -> Path:
        return self.run_dir / "done.json"


def zoo_hyperparams_entry(algo: str, env: str, conf: str | None = None) -> str:
    """Which entry of the zoo's hyperparameter file the zoo will use: the env's own or ``default``."""
    import yaml

    if algo == "anq":
        from sb3_anq.zoo import PRESETS, hyperparams_path

        path = Path(hyperparams_path(conf)) if conf in PRESETS else Path(conf or hyperparams_path())
    else:
        import rl_zoo3

        path = Path(conf) if conf else Path(rl_zoo3.__file__).parent / "hyperparams" / f"{algo}.yml"
    label = f"-conf {conf}: " if conf else ""
    if not path.exists():
        return label + "?"
    entries = yaml.safe_load(path.read_text())
    return label + ("own entry" if env in entries else ("default" if "default" in entries else "missing"))


def parse_confs(values: list[str]) -> dict[str, str]:
    """``anq=paper`` -> {"anq": "paper"}: the zoo's -conf (a file, or an sb3-anq preset name) per zoo algo or label."""
    confs: dict[str, str] = {}
    for value in values:
        algo, sep, conf = value.partition("=")
        if not sep or not algo or not conf:
            raise SystemExit(f"--conf expects ALGO=FILE_OR_PRESET (e.g. anq=paper), got {value!r}")
        confs[algo] = conf
    return confs


def parse_params(values: list[str]) -> dict[str, list[str]]:
    """``anq:train_freq:2000`` -> {"anq": ["train_freq:2000"]}: extra zoo ``-params`` per algo."""
    params: dict[str, list[str]] = {}
    for value in values:
        algo, sep, rest = value.partition(":")
        if not sep or ":" not in rest:
            raise SystemExit(f"--hyperparams expects ALGO:KEY:VALUE (e.g. anq:train_freq:2000), got {value!r}")
        params.setdefault(algo, []).append(rest)
    return params


def parse_variants(values: list[str], algos: list[str]) -> dict[str, str]:
    """``anq-tf5k=anq`` -> {"anq-tf5k": "anq"}: a label for the same zoo algo with other -params."""
    variants: dict[str, str] = {}
    for value in values:
        label, sep, algo = value.partition("=")
        if not sep or not label or not algo or label == algo:
            raise SystemExit(f"--variant expects LABEL=ALGO (e.g. anq-tf5k=anq), got {value!r}")
        if label not in algos:
            raise SystemExit(f"--variant {value!r}: add {label!r} to --algos to run it")
        variants[label] = algo
    return variants


def build_jobs(args: argparse.Namespace) -> list[Job]:
    extra = parse_params(args.hyperparams)
    variants = parse_variants(args.variant, args.algos)
    confs = parse_confs(args.conf)
    for name in confs:
        if name not in args.algos and name not in variants.values():
            raise SystemExit(f"--conf names {name!r}, neither a label in --algos {args.algos} nor a zoo algo they run")
    matches: dict[str, str] = {}
    for value in args.match_wall_clock:
        algo, sep, ref = value.partition("=")
        if not sep or algo not in args.algos or ref not in args.algos or algo == ref:
            raise SystemExit(f"--match-wall-clock expects ALGO=REF with both in --algos, got {value!r}")
        matches[algo] = ref
    for algo in extra:
        if algo not in args.algos:
            raise SystemExit(f"--hyperparams names {algo!r}, which is not in --algos {args.algos}")
    jobs: dict[tuple[str, str, int], Job] = {}
    # Seed-major order: an interrupted or half-finished sweep has the first seeds of every column.
    for seed in args.seeds:
        for env in args.envs:
            for algo in args.algos:
                settings = {
                    "n_timesteps": args.n_timesteps,
                    "eval_freq": args.eval_freq,
                    "eval_episodes": args.eval_episodes,
                    "params": extra.get(algo, []),
                    "time_budget": args.time_budget,
                    "match_wall_clock": matches.get(algo),
                }
                if algo in variants:
                    settings["zoo_algo"] = variants[algo]
                # A label's own -conf, else its zoo algo's; recorded only when given: older runs stay valid.
                conf = confs.get(algo, confs.get(variants.get(algo, algo)))
                if conf is not None:
                    settings["conf"] = conf
                jobs[(algo, env, seed)] = Job(env, algo, seed, args.runs / env / algo / f"seed{seed}", settings,
                                              zoo_algo=variants.get(algo, algo))
    for (algo, env, seed), job in jobs.items():
        if algo in matches:
            job.wait_for = jobs[(matches[algo], env, seed)]
            # the budget comes from the reference run: if that one is rerun with other settings, so is this
            job.settings["match_wall_clock"] = {"algo": matches[algo], "settings": job.wait_for.settings}
    return list(jobs.values())


def move_aside(path: Path, why: str) -> None:
    target = path.with_name(f"{path.name}.{why}-{time.strftime('%Y%m%d-%H%M%S')}")
    shutil.move(str(path), str(target))
    print(f"  moved {path} to {target.name} ({why})", flush=True)


def lock_run(run_dir: Path) -> IO[str] | None:
    """
    An exclusive lock on the job folder ``run_dir`` (created if missing), or None where another
    process holds it: the job runs in another harness. ``flock`` is released when every holder has
    closed it or died, so a killed harness or job leaves no stale lock.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    handle = open(run_dir / "running.lock", "a")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        return None
    return handle


def check_done(job: Job) -> bool:
    """
    True if there is nothing to run for this job: it finished with the same settings (resume), or it
    is running in another harness (status "elsewhere", left alone). Moves stale runs aside.
    """
    if not job.run_dir.exists():
        return False
    if job.done_file.exists():
        done = json.loads(job.done_file.read_text())
        if done.get("settings") == job.settings:
            job.status = "done"
            return True
        why = "other-settings"
    else:
        why = "interrupted"
    lock = lock_run(job.run_dir)
    if lock is None:
        job.status, job.message = "elsewhere", "running in another harness (its folder is locked)"
        print(f"  {job.name}: {job.message}; left alone", flush=True)
        return True
    lock.close()
    move_aside(job.run_dir, why)
    return False


def job_command(job: Job, time_budget: float | None, threads: int) -> list[str]:
    cmd = [sys.executable, "-m", "benchmarks.zoo_job", "--timing-file", str(job.timing_file)]
    if time_budget is not None:
        cmd += ["--time-budget", f"{time_budget:.3f}"]
    cmd += ["--", "--algo", job.zoo_algo or job.algo, "--env", job.env, "-n", str(job.settings["n_timesteps"]),
            "--seed", str(job.seed), "--eval-freq", str(job.settings["eval_freq"]),
            "--eval-episodes", str(job.settings["eval_episodes"]), "--n-eval-envs", "1",
            "--num-threads", str(threads), "-f", str(job.run_dir / "logs"), "--log-interval", "-1"]
    if job.settings.get("conf"):
        cmd += ["-conf", job.settings["conf"]]
    if job.settings["params"]:
        cmd += ["-params", *job.settings["params"]]
    return cmd


# ---------------------------------------------------------------- which machine


#: CPU flags that decide which floating-point kernels numpy, torch and FAISS take (the rest of
#: /proc/cpuinfo's flags are kept in done.json too).
SIMD_FLAGS = ("sse4_1", "sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl",
              "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8", "asimd", "sve")
#: The distributions whose versions are recorded (import name, reported name).
VERSIONED = (("numpy", "numpy"), ("torch", "torch"), ("faiss", "faiss"), ("stable_baselines3", "stable-baselines3"),
             ("rl_zoo3", "rl_zoo3"), ("gymnasium", "gymnasium"), ("mujoco", "mujoco"), ("sb3_anq", "sb3-anq"))


def cpu_info() -> dict:
    """CPU model and flags (Linux ``/proc/cpuinfo``; ``platform`` elsewhere)."""
    import platform

    model, flags = None, []
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "Model", "cpu model") and model is None:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = value.split()
    except OSError:
        pass
    model = model or platform.processor() or platform.machine()
    return {"model": model, "machine": platform.machine(), "logical_cores": os.cpu_count(),
            "simd_flags": [f for f in SIMD_FLAGS if f in flags], "flags": flags}


def _kernels() -> dict:
    """The SIMD paths the libraries chose at run time (what differs between CPUs)."""
    kernels: dict = {}
    try:
        try:
            from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__
        except ImportError:  # numpy < 2
            from numpy.core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__
        kernels["numpy_baseline"] = list(__cpu_baseline__)
        kernels["numpy_dispatch"] = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    except Exception as error:  # noqa: BLE001 - a numpy without these internals
        kernels["numpy"] = f"unknown ({error})"
    try:
        import torch

        kernels["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    except Exception as error:  # noqa: BLE001
        kernels["torch_cpu_capability"] = f"unknown ({error})"
    try:
        import faiss

        kernels["faiss_compile_options"] = faiss.get_compile_options().strip()
        if hasattr(faiss, "SIMDConfig"):  # faiss >= 1.12 with dynamic dispatch: the level it runs at
            kernels["faiss_simd_level"] = faiss.SIMDConfig.get_level_name()
    except Exception as error:  # noqa: BLE001
        kernels["faiss_compile_options"] = f"unknown ({error})"
    return kernels


def _threads() -> dict:
    threads: dict = {name: os.environ.get(name) for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    try:
        import torch

        threads["torch_num_threads"] = torch.get_num_threads()
        threads["torch_interop_threads"] = torch.get_num_interop_threads()
    except Exception as error:  # noqa: BLE001
        threads["torch_num_threads"] = f"unknown ({error})"
    try:
        import faiss

        threads["faiss_omp_threads"] = faiss.omp_get_max_threads()
    except Exception as error:  # noqa: BLE001
        threads["faiss_omp_threads"] = f"unknown ({error})"
    return threads


def _versions() -> dict:
    import importlib
    import platform

    versions = {"python": platform.python_version()}
    for module, name in VERSIONED:
        try:
            versions[name] = str(importlib.import_module(module).__version__)
        except Exception as error:  # noqa: BLE001 - not installed, or broken: say so
            versions[name] = f"not importable ({type(error).__name__})"
    return versions


def _git_commit() -> str | None:
    """The commit of the sb3-anq checkout the jobs import (``+dirty`` with uncommitted changes), if a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if commit.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                               text=True, timeout=10).stdout.strip()
        return commit.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def local_machine_info() -> dict:
    """What this interpreter runs on, as seen from inside it (``machine_info`` runs it in the job's environment)."""
    import platform

    return {"cpu": cpu_info(), "platform": platform.platform(), "kernels": _kernels(), "threads": _threads(),
            "versions": _versions(), "sb3_anq_commit": _git_commit()}


def _print_machine_info() -> None:
    print(json.dumps(local_machine_info()))


def job_environment(threads: int) -> dict[str, str]:
    """The environment a job runs in: one thread count for OpenMP/MKL, the repository on PYTHONPATH."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH")]))
    return env


_MACHINE_CACHE: dict[int, dict] = {}


def machine_info(threads: int) -> dict:
    """
    The machine record of a job with ``threads`` threads, measured by the job's interpreter in the
    job's environment (one short subprocess per thread count and sweep, cached). Never raises: a
    probe that fails is recorded as ``{"error": ...}`` and the job runs anyway.
    """
    if threads not in _MACHINE_CACHE:
        code = "import benchmarks.compare as c; c._print_machine_info()"
        try:
            probe = subprocess.run([sys.executable, "-c", code], env=job_environment(threads), capture_output=True,
                                   text=True, timeout=300)
            info = json.loads(probe.stdout.strip().splitlines()[-1]) if probe.returncode == 0 else \
                {"error": f"probe exit code {probe.returncode}: {probe.stderr.strip().splitlines()[-1:]}"}
        except (OSError, subprocess.SubprocessError, ValueError, IndexError) as error:
            info = {"error": f"probe failed: {error}"}
        info.setdefault("threads", {})["zoo_num_threads"] = threads  # the zoo's --num-threads (torch.set_num_threads)
        _MACHINE_CACHE[threads] = info
    return json.loads(json.dumps(_MACHINE_CACHE[threads]))  # a copy per job


def start(job: Job, threads: int) -> bool:
    """Start the job's process; False where another harness on the same ``--runs`` started it meanwhile."""
    budget = job.settings["time_budget"]
    if job.wait_for is not None:
        ref = json.loads((job.wait_for.run_dir / "timing.json").read_text())
        budget = ref["train_seconds"] if budget is None else min(budget, ref["train_seconds"])
    job.lock = lock_run(job.run_dir)
    if job.lock is None:
        job.status, job.message = "elsewhere", "started by another harness (its folder is locked)"
        print(f"  {job.name}: {job.message}; left alone", flush=True)
        return False
    job.machine = machine_info(threads)
    env = job_environment(threads)
    log = open(job.run_dir / "output.log", "w")
    job.time_budget_used = budget
    # the job's process holds the lock too: it outlives a harness that is killed
    job.process = subprocess.Popen(job_command(job, budget, threads), stdout=log, stderr=subprocess.STDOUT, env=env,
                                   pass_fds=(job.lock.fileno(),))
    job.status = "running"
    job.started = time.time()
    note = f" (wall-clock budget {budget:.0f} s)" if budget is not None else ""
    print(f"[{time.strftime('%H:%M:%S')}] start {job.name}{note}", flush=True)
    return True


def finish(job: Job) -> None:
    rc = job.process.returncode
    if job.lock is not None:
        job.lock.close()
        job.lock = None
    took = time.time() - job.started
    summary_file = job.run_dir / "timing.json"
    if rc == 0 and summary_file.exists():
        summary = json.loads(summary_file.read_text())
        record = {"settings": job.settings, "summary": summary, "wall_seconds": round(took, 1),
                  "time_budget_used": job.time_budget_used, "machine": job.machine}
        job.done_file.write_text(json.dumps(record, indent=1))
        job.status = "done"
        print(f"[{time.strftime('%H:%M:%S')}] done  {job.name}: {summary['timesteps']} steps, "
              f"{summary['train_seconds']:.0f} s training, {took:.0f} s in all", flush=True)
    else:
        tail = (job.run_dir / "output.log").read_text(errors="replace").strip().splitlines()[-5:]
        job.status = "failed"
        job.message = f"exit code {rc}" + (f": {tail[-1]}" if tail else "")
        print(f"[{time.strftime('%H:%M:%S')}] FAILED {job.name} ({job.message}); log: {job.run_dir / 'output.log'}",
              flush=True)


def run_all(jobs: list[Job], n_parallel: int, threads: int) -> None:
    pending = [job for job in jobs if not check_done(job)]
    print(f"{len(jobs) - len(pending)} of {len(jobs)} jobs already done; running {len(pending)}, "
          f"{n_parallel} at a time", flush=True)
    running: list[Job] = []
    try:
        while pending or running:
            for job in list(running):
                if job.process.poll() is not None:
                    running.remove(job)
                    finish(job)
            for job in list(pending):
                if job.wait_for is not None and job.wait_for.status in ("failed", "skipped", "elsewhere"):
                    pending.remove(job)
                    job.status = "skipped"
                    job.message = (f"needs {job.wait_for.name}, which runs in another harness" if job.wait_for.status ==
                                   "elsewhere" else f"needs {job.wait_for.name}, which failed")
                    print(f"skip {job.name}: {job.message}", flush=True)
            ready = [job for job in pending if job.wait_for is None or job.wait_for.status == "done"]
            while ready and len(running) < n_parallel:
                job = ready.pop(0)
                pending.remove(job)
                if start(job, threads):
                    running.append(job)
            if not ready and not running and pending:
                raise RuntimeError(f"no job can start: {[j.name for j in pending]}")
            time.sleep(1.0)
    except KeyboardInterrupt:
        for job in running:
            job.process.terminate()
        raise


# ---------------------------------------------------------------- report


def load_evaluations(jobs: list[Job]) -> list[dict]:
    rows = []
    for job in jobs:
        if job.status != "done" or not job.timing_file.exists():
            continue
        with open(job.timing_file) as f:
            for row in csv.DictReader(f):
                rows.append({"env": job.env, "algo": job.algo, "seed": job.seed,
                             "timestep": int(row["timestep"]), "train_seconds": float(row["train_seconds"]),
                             "mean_return": float(row["mean_return"]), "std_return": float(row["std_return"]),
                             "n_episodes": int(row["n_episodes"])})
    return rows


def per_seed_curves(rows: list[dict], env: str, algo: str) -> list[list[dict]]:
    seeds = sorted({r["seed"] for r in rows if r["env"] == env and r["algo"] == algo})
    return [sorted((r for r in rows if r["env"] == env and r["algo"] == algo and r["seed"] == s),
                   key=lambda r: r["timestep"]) for s in seeds]


def fmt(values: list[float], digits: int = 0) -> str:
    """One table cell over seeds: ``mean ± std [min, max]`` (the seed spread beside the moments)."""
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return (f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f} "
            f"[{np.min(values):.{digits}f}, {np.max(values):.{digits}f}]")


def machine_of(job: Job) -> dict | None:
    """The machine record of a finished job (None: run before machines were recorded, or not done)."""
    if job.status != "done" or not job.done_file.exists():
        return None
    return json.loads(job.done_file.read_text()).get("machine")


def _machine_key(machine: dict) -> str:
    """Jobs on the same machine with the same software share a label (the commit is listed, not keyed)."""
    return json.dumps({k: v for k, v in machine.items() if k != "sb3_anq_commit"}, sort_keys=True)


def machine_labels(jobs: list[Job]) -> tuple[dict[str, str], dict[str, dict]]:
    """``({job name: "M1"}, {"M1": machine record})``, numbered in job order, over all envs of a sweep."""
    labels: dict[str, str] = {}
    machines: dict[str, dict] = {}
    by_key: dict[str, str] = {}
    for job in jobs:
        machine = machine_of(job)
        if machine is None:
            continue
        key = _machine_key(machine)
        if key not in by_key:
            by_key[key] = f"M{len(by_key) + 1}"
            machines[by_key[key]] = machine
        labels[job.name] = by_key[key]
    return labels, machines


def _describe_machine(machine: dict, commits: list[str]) -> str:
    if "error" in machine and "cpu" not in machine:
        return f"not measured ({machine['error']})"
    cpu, kernels, threads, versions = (machine.get(k, {}) for k in ("cpu", "kernels", "threads", "versions"))
    numpy_kernels = "+".join(kernels.get("numpy_baseline", [])) + (
        " dispatch " + ",".join(kernels["numpy_dispatch"]) if kernels.get("numpy_dispatch") else "")
    faiss_kernels = kernels.get("faiss_simd_level", "") + f" ({kernels.get('faiss_compile_options', '?')})"
    thread_text = (f"OMP_NUM_THREADS={threads.get('OMP_NUM_THREADS')}, MKL_NUM_THREADS={threads.get('MKL_NUM_THREADS')}, "
                   f"torch {threads.get('torch_num_threads')} (interop {threads.get('torch_interop_threads')}), "
                   f"faiss {threads.get('faiss_omp_threads')}, zoo --num-threads {threads.get('zoo_num_threads')}")
    version_text = ", ".join(f"{name} {version}" for name, version in versions.items())
    commit_text = f"; sb3-anq commit {', '.join(commits)}" if commits else ""
    return (f"{cpu.get('model', '?')} ({cpu.get('machine', '?')}, {cpu.get('logical_cores', '?')} logical cores; "
            f"SIMD flags {' '.join(cpu.get('simd_flags', [])) or 'none found'}); {machine.get('platform', '?')}; "
            f"kernels: numpy {numpy_kernels or '?'}, torch {kernels.get('torch_cpu_capability', '?')}, faiss {faiss_kernels}; "
            f"threads: {thread_text}; {version_text}{commit_text}")


def machines_section(env: str, jobs: list[Job], labels: dict[str, str], machines: dict[str, dict]) -> str:
    """The summary's list of the machines this env's jobs ran on, and which jobs ran where."""
    done = [j for j in jobs if j.env == env and j.status == "done"]
    lines = ["### Machines", "",
             "Runs are deterministic on one machine but not across CPUs (floating-point kernels differ, and RL "
             "amplifies the differences): a single seed's curve is a sample, and only means over seeds compare "
             "across machines. Every job's record is the `machine` entry of its `done.json`.", ""]
    for label, machine in machines.items():
        on = [j for j in done if labels.get(j.name) == label]
        if not on:
            continue
        commits = sorted({str(json.loads(j.done_file.read_text())["machine"].get("sb3_anq_commit")) for j in on})
        lines.append(f"- **{label}** ({_jobs_text(on)}): {_describe_machine(machine, commits)}")
    unrecorded = [j for j in done if j.name not in labels]
    if unrecorded:
        lines.append(f"- not recorded ({_jobs_text(unrecorded)}): run before `benchmarks.compare` recorded machines")
    return "\n".join(lines)


def _jobs_text(jobs: list[Job]) -> str:
    by_algo: dict[str, list[int]] = {}
    for job in jobs:
        by_algo.setdefault(job.algo, []).append(job.seed)
    return "; ".join(f"{algo} seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, sorted(seeds)))}"
                     for algo, seeds in by_algo.items())


def _machine_cell(algo_jobs: list[Job], labels: dict[str, str]) -> str:
    done = [j for j in algo_jobs if j.status == "done"]
    if not done:
        return "-"
    counts: dict[str, int] = {}
    for job in done:
        label = labels.get(job.name, "not recorded")
        counts[label] = counts.get(label, 0) + 1
    if len(counts) == 1:
        return next(iter(counts))
    return ", ".join(f"{label} ×{n}" for label, n in counts.items())


def value_at(curve: list[dict], timestep: int) -> float | None:
    """Return of the last evaluation at or before ``timestep``."""
    before = [r for r in curve if r["timestep"] <= timestep]
    return before[-1]["mean_return"] if before else None


def summary_table(env: str, algos: list[str], jobs: list[Job], rows: list[dict], n_timesteps: int,
                  fraction: float, variants: dict[str, str], params: dict[str, list[str]],
                  target: float | None = None, labels: dict[str, str] | None = None) -> str:
    at = int(n_timesteps * fraction)
    target_head = f" first eval >= {target:g} (steps) |" if target is not None else ""

    def params_text(algo: str) -> str:
        return "".join(f", {p}" for p in params.get(algo, []))

    lines = [
        f"| algo | zoo hyperparameters | seeds done | env steps | final return | return at {at // 1000}k steps "
        f"| best return |{target_head} training wall-clock s | env steps/s | peak RSS MiB | published (RL Zoo) | machine |",
        "|---|---|---:|---:|---:|---:|---:|" + ("---:|" if target is not None else "") + "---:|---:|---:|---:|---|",
    ]
    for algo in algos:
        algo_jobs = [j for j in jobs if j.env == env and j.algo == algo]
        conf = next((j.settings.get("conf") for j in algo_jobs), None)
        done = [j for j in algo_jobs if j.status == "done"]
        summaries = [json.loads(j.done_file.read_text())["summary"] for j in done]
        curves = [c for c in per_seed_curves(rows, env, algo) if c]
        finals = [c[-1]["mean_return"] for c in curves]
        at_fraction = [v for v in (value_at(c, at) for c in curves if c[-1]["timestep"] >= at) if v is not None]
        best = [max(r["mean_return"] for r in c) for c in curves]
        steps = [s["timesteps"] for s in summaries]
        seconds = [s["train_seconds"] for s in summaries]
        speed = [s["timesteps"] / s["train_seconds"] for s in summaries if s["train_seconds"] > 0]
        rss = [s["peak_rss_mib"] for s in summaries if "peak_rss_mib" in s]
        rss_note = f" ({len(rss)} of {len(summaries)} seeds)" if 0 < len(rss) < len(summaries) else ""
        target_cell = ""
        if target is not None:
            firsts = [next((r["timestep"] for r in c if r["mean_return"] >= target), None) for c in curves]
            reached = [f for f in firsts if f is not None]
            target_cell = f" {fmt(reached)} ({len(reached)} of {len(curves)} seeds) |" if curves else " - |"
        budget = ""
        if any(s.get("stopped_by_budget") for s in summaries):
            budget = " (time budget)"
        failed = [j for j in algo_jobs if j.status in ("failed", "skipped")]
        seeds_text = f"{len(done)}/{len(algo_jobs)}" + (f" ({len(failed)} failed)" if failed else "")
        lines.append(
            f"| {algo} | {zoo_hyperparams_entry(variants.get(algo, algo), env, conf)}{params_text(algo)} | {seeds_text} | {fmt(steps)}{budget} | {fmt(finals)} "
            f"| {fmt(at_fraction)} | {fmt(best)} |{target_cell} {fmt(seconds)} | {fmt(speed)} | {fmt(rss)}{rss_note} "
            f"| {published(env, algo)} | {_machine_cell(algo_jobs, labels or {})} |"
        )
    return "\n".join(lines)


def plot_curves(env: str, algos: list[str], rows: list[dict], out_dir: Path, n_episodes: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for x_key, x_label, file_name in (("timestep", "env steps", "curves_steps.png"),
                                      ("train_seconds", "training wall-clock (s, evaluation excluded)",
                                       "curves_wallclock.png")):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for algo in algos:
            curves = [c for c in per_seed_curves(rows, env, algo) if c]
            if not curves:
                continue
            n = min(len(c) for c in curves)  # evaluations that every seed has, by index
            x = np.array([[c[i][x_key] for i in range(n)] for c in curves]).mean(axis=0)
            y = np.array([[c[i]["mean_return"] for i in range(n)] for c in curves])
            mean, std = y.mean(axis=0), y.std(axis=0)
            ax.plot(x, mean, marker="o", markersize=3, label=f"{algo} ({len(curves)} seeds)")
            ax.fill_between(x, mean - std, mean + std, alpha=0.2)
        ax.set_xlabel(x_label)
        ax.set_ylabel(f"eval return (mean of {n_episodes} deterministic episodes)")
        ax.set_title(env)
        if x_key == "train_seconds":
            ax.set_xscale("symlog", linthresh=10)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out_dir / file_name, dpi=110)
        plt.close(fig)


def zoo_config(job: Job) -> Path | None:
    """The ``config.yml`` the zoo saved for a job (its effective hyperparameters), the last run if several."""
    found = list((job.run_dir / "logs" / (job.zoo_algo or job.algo)).glob(f"{job.env}_*/{job.env}/config.yml"))
    return max(found, key=lambda p: int(p.parts[-3].rpartition("_")[2] or 0)) if found else None


def record_jobs(env: str, jobs: list[Job], out_dir: Path) -> None:
    """Copy each finished job's ``done.json`` (settings, machine, commit) and zoo ``config.yml`` beside the table.

    They make the results folder traceable on its own: ``done_<label>_seed<S>.json`` names the commit
    (``machine.sb3_anq_commit``), ``config_<label>_seed<S>.yml`` holds the hyperparameters the zoo used
    (the entry with ``-params`` applied). ``benchmarks.table`` reads these files.
    """
    for job in jobs:
        if job.env != env or job.status != "done" or not job.done_file.exists():
            continue
        shutil.copyfile(job.done_file, out_dir / f"done_{job.algo}_seed{job.seed}.json")
        config = zoo_config(job)
        if config is not None:
            shutil.copyfile(config, out_dir / f"config_{job.algo}_seed{job.seed}.yml")


def write_report(args: argparse.Namespace, jobs: list[Job]) -> None:
    for job in jobs:
        if job.status == "pending" and job.done_file.exists():
            job.status = "done"
        elif job.status == "done" and not job.done_file.exists():
            # another harness on the same --runs, with other settings for this label, moved the run aside
            job.status, job.message = "skipped", (f"its run was moved aside since it finished (another sweep on the same "
                                                  f"--runs with other settings for {job.algo}?): {job.run_dir}.*")
    rows = load_evaluations(jobs)
    labels, machines = machine_labels(jobs)  # numbered over the whole sweep: M1 is the same machine in every env
    for env in args.envs:
        out_dir = args.out / env
        out_dir.mkdir(parents=True, exist_ok=True)
        env_rows = [r for r in rows if r["env"] == env]
        with open(out_dir / "evaluations.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["algo", "seed", "timestep", "train_seconds", "mean_return",
                                                   "std_return", "n_episodes"])
            writer.writeheader()
            for r in sorted(env_rows, key=lambda r: (r["algo"], r["seed"], r["timestep"])):
                writer.writerow({k: r[k] for k in writer.fieldnames})
        table = summary_table(env, args.algos, jobs, rows, args.n_timesteps, args.fraction,
                              parse_variants(args.variant, args.algos), parse_params(args.hyperparams),
                              args.target_return, labels)
        failures = [f"- {j.name}: {j.status}, {j.message}" for j in jobs if j.env == env and j.status in
                    ("failed", "skipped")]
        header = (f"## {env}\n\nBudget {args.n_timesteps} env steps"
                  + (f", wall-clock budget {args.time_budget:.0f} s" if args.time_budget else "")
                  + "".join(f", {m} at {r}'s wall-clock (same env and seed)" for m, r in
                            (v.split("=") for v in args.match_wall_clock))
                  + f"; evaluation every {args.eval_freq} steps, {args.eval_episodes} deterministic episodes on a "
                  f"separate env; a seed's return is its evaluation mean, and every cell is mean ± std [min, max] "
                  f"over seeds; only means over seeds compare across machines (see Machines). "
                  f"Wall-clock excludes evaluation. Published column: RL Zoo benchmark, one run, not measured here.\n")
        extra = "\n\nFailed or skipped jobs:\n" + "\n".join(failures) if failures else ""
        machines_text = "\n\n" + machines_section(env, jobs, labels, machines)
        (out_dir / "summary.md").write_text(header + "\n" + table + extra + machines_text + "\n")
        record_jobs(env, jobs, out_dir)
        plot_curves(env, args.algos, env_rows, out_dir, args.eval_episodes)
        print(f"\n{header}\n{table}{extra}{machines_text}\n(wrote {out_dir}/evaluations.csv, summary.md, curves_*.png, "
              f"done_*.json, config_*.yml)")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.compare", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", required=True)
    parser.add_argument("--algos", nargs="+", default=["anq", "ppo", "trpo", "sac"],
                        help="run in this order (any zoo algo; anq is sb3-anq's)")
    parser.add_argument("--n-timesteps", type=int, default=200_000, help="env steps per job (the cap under a time budget)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--eval-freq", type=int, default=20_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--time-budget", type=float, default=None, help="same training wall-clock (s) for every algo")
    parser.add_argument("--match-wall-clock", nargs="*", default=[], metavar="ALGO=REF",
                        help="give ALGO the training wall-clock REF took on the same env and seed")
    parser.add_argument("--hyperparams", nargs="*", default=[], metavar="ALGO:KEY:VALUE",
                        help="extra zoo -params for one algo, e.g. anq:train_freq:2000")
    parser.add_argument("--conf", nargs="*", default=[], metavar="ALGO=CONF",
                        help="the zoo's -conf for one zoo algo or one label of --algos (the label's wins): a "
                             "hyperparameter file, or for anq a preset (anq=paper, anq-bare=paper)")
    parser.add_argument("--variant", nargs="*", default=[], metavar="LABEL=ALGO",
                        help="LABEL in --algos runs zoo algo ALGO (with its own --hyperparams), e.g. anq-tf5k=anq")
    parser.add_argument("--target-return", type=float, default=None,
                        help="the table also gives the first evaluation step at which this return was reached")
    parser.add_argument("--fraction", type=float, default=0.5, help="the table also gives the return at this fraction of the budget")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="jobs at once (default: number of cores)")
    parser.add_argument("--threads", type=int, default=1, help="threads per job")
    parser.add_argument("--runs", type=Path, default=Path("logs/compare"), help="where the zoo runs go")
    parser.add_argument("--out", type=Path, default=Path("results/compare"), help="where tables, CSVs and plots go")
    parser.add_argument("--report-only", action="store_true", help="only rebuild the tables and plots")
    args = parser.parse_args(argv)
    if args.n_timesteps <= 0 or args.eval_freq <= 0 or args.eval_episodes <= 0 or args.jobs <= 0:
        raise SystemExit("--n-timesteps, --eval-freq, --eval-episodes and --jobs must be positive")
    if not 0 < args.fraction <= 1:
        raise SystemExit(f"--fraction must be in (0, 1], got {args.fraction}")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    jobs = build_jobs(args)
    if not args.report_only:
        run_all(jobs, args.jobs, args.threads)
    write_report(args, jobs)
    failed = [j for j in jobs if j.status in ("failed", "skipped")]
    if failed:
        print(f"\n{len(failed)} job(s) failed or were skipped: " + "; ".join(f"{j.name} ({j.message})" for j in failed))


if __name__ == "__main__":
    main()

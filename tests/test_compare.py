"""The comparison harness (benchmarks.compare / benchmarks.zoo_job): scheduling, resume, failures, report."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import compare

REPO = Path(__file__).resolve().parents[1]


def args_for(tmp_path: Path, *extra: str):
    parser_args = ["--envs", "Pendulum-v1", "--algos", "anq", "sac", "--n-timesteps", "600", "--seeds", "0",
                   "--eval-freq", "300", "--eval-episodes", "2", "--runs", str(tmp_path / "runs"),
                   "--out", str(tmp_path / "out"), *extra]
    return parser_args


def test_bad_arguments_are_named():
    with pytest.raises(SystemExit, match="ALGO:KEY:VALUE"):
        compare.parse_params(["anq:train_freq"])
    with pytest.raises(SystemExit, match="ALGO=REF"):
        compare.main(["--envs", "Pendulum-v1", "--algos", "sac", "--match-wall-clock", "sac=anq", "--report-only"])
    with pytest.raises(SystemExit, match="not in --algos"):
        compare.main(["--envs", "Pendulum-v1", "--algos", "sac", "--hyperparams", "anq:gamma:0.9", "--report-only"])


def test_variant_runs_the_same_zoo_algo_under_its_own_label(tmp_path):
    args = _parse(args_for(tmp_path, "--algos", "anq", "anq-tf5k", "--variant", "anq-tf5k=anq",
                           "--hyperparams", "anq-tf5k:train_freq:5000"))
    jobs = {j.algo: j for j in compare.build_jobs(args)}
    cmd = compare.job_command(jobs["anq-tf5k"], None, 1)
    assert cmd[cmd.index("--algo") + 1] == "anq" and cmd[-2:] == ["-params", "train_freq:5000"]
    assert jobs["anq-tf5k"].run_dir.parent.name == "anq-tf5k"
    assert "-params" not in compare.job_command(jobs["anq"], None, 1)
    with pytest.raises(SystemExit, match="add 'x' to --algos"):
        compare.parse_variants(["x=anq"], ["anq"])


def test_conf_preset_is_passed_and_recorded_only_when_given(tmp_path):
    plain = {j.algo: j for j in compare.build_jobs(_parse(args_for(tmp_path, "--algos", "anq", "ppo")))}
    assert "conf" not in plain["anq"].settings and "-conf" not in compare.job_command(plain["anq"], None, 1)
    args = _parse(args_for(tmp_path, "--algos", "anq", "small", "ppo", "--variant", "small=anq", "--conf", "anq=paper"))
    jobs = {j.algo: j for j in compare.build_jobs(args)}
    for label in ("anq", "small"):  # a variant of anq gets anq's -conf
        cmd = compare.job_command(jobs[label], None, 1)
        assert cmd[cmd.index("-conf") + 1] == "paper" and jobs[label].settings["conf"] == "paper"
    assert "-conf" not in compare.job_command(jobs["ppo"], None, 1) and "conf" not in jobs["ppo"].settings
    assert compare.zoo_hyperparams_entry("anq", "Hopper-v4", "paper") == "-conf paper: own entry"
    with pytest.raises(SystemExit, match="--conf expects"):
        compare.parse_confs(["paper"])
    # A label's own -conf: the entry and the paper's settings side by side in one sweep.
    args = _parse(args_for(tmp_path, "--algos", "anq", "anq-bare", "--variant", "anq-bare=anq", "--conf", "anq-bare=paper"))
    jobs = {j.algo: j for j in compare.build_jobs(args)}
    assert "conf" not in jobs["anq"].settings and "-conf" not in compare.job_command(jobs["anq"], None, 1)
    cmd = compare.job_command(jobs["anq-bare"], None, 1)
    assert cmd[cmd.index("-conf") + 1] == "paper" and cmd[cmd.index("--algo") + 1] == "anq"
    with pytest.raises(SystemExit, match="--conf names 'sac'"):
        compare.build_jobs(_parse(args_for(tmp_path, "--algos", "anq", "--conf", "sac=paper")))


def write_fake_run(job: compare.Job, returns: list[float], seconds: list[float], timesteps: list[int],
                   machine: dict | None = None) -> None:
    job.run_dir.mkdir(parents=True)
    with open(job.timing_file, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["timestep", "train_seconds", "eval_seconds", "mean_return", "std_return", "n_episodes"])
        for t, s, r in zip(timesteps, seconds, returns):
            writer.writerow([t, s, 0.1, r, 1.0, 2])
    summary = {"timesteps": timesteps[-1], "train_seconds": seconds[-1], "eval_seconds": 0.2,
               "time_budget": None, "stopped_by_budget": False}
    (job.run_dir / "timing.json").write_text(json.dumps(summary))
    record = {"settings": job.settings, "summary": summary}
    if machine is not None:  # runs from before machine records have none
        record["machine"] = machine
    job.done_file.write_text(json.dumps(record))


def test_resume_skips_done_jobs_and_moves_stale_ones_aside(tmp_path):
    parser_args = args_for(tmp_path, "--seeds", "0", "1", "--match-wall-clock", "sac=anq")
    args = _parse(parser_args)
    jobs = compare.build_jobs(args)
    by_name = {(j.algo, j.seed): j for j in jobs}
    assert by_name[("sac", 0)].wait_for is by_name[("anq", 0)]
    write_fake_run(by_name[("anq", 0)], [-1500, -900], [1.0, 2.0], [300, 600])
    by_name[("anq", 1)].run_dir.mkdir(parents=True)  # an interrupted job: no done.json
    assert compare.check_done(by_name[("anq", 0)])
    assert not compare.check_done(by_name[("anq", 1)])
    assert not by_name[("anq", 1)].run_dir.exists()
    assert len(list(by_name[("anq", 1)].run_dir.parent.glob("seed1.interrupted-*"))) == 1

    # Other settings for anq: its finished run is moved aside (kept, not deleted), and the sac job
    # that takes its budget from it changes its settings too.
    args2 = _parse(parser_args + ["--hyperparams", "anq:gamma:0.9"])
    jobs2 = {(j.algo, j.seed): j for j in compare.build_jobs(args2)}
    assert jobs2[("sac", 0)].settings != by_name[("sac", 0)].settings
    assert not compare.check_done(jobs2[("anq", 0)])
    assert len(list(jobs2[("anq", 0)].run_dir.parent.glob("seed0.other-settings-*"))) == 1


def test_a_job_running_in_another_harness_is_left_alone(tmp_path):
    """A second harness on the same --runs folder neither moves a running job aside nor runs it again."""
    jobs = {(j.algo, j.seed): j for j in compare.build_jobs(_parse(args_for(tmp_path)))}
    job = jobs[("anq", 0)]
    held = compare.lock_run(job.run_dir)  # the first harness, with the job running: no done.json yet
    assert held is not None and compare.lock_run(job.run_dir) is None
    assert compare.check_done(job) and job.status == "elsewhere" and job.run_dir.exists()
    job.status = "pending"  # it was pending here when the other harness started it: started there, not here
    assert not compare.start(job, threads=1) and job.status == "elsewhere" and job.process is None
    held.close()  # the first harness was killed with its job: the folder is an interrupted run again
    job.status = "pending"
    assert not compare.check_done(job) and not job.run_dir.exists()
    assert len(list(job.run_dir.parent.glob("seed0.interrupted-*"))) == 1


def test_report_from_runs(tmp_path):
    args = _parse(args_for(tmp_path, "--seeds", "0", "1"))
    jobs = compare.build_jobs(args)
    for job in jobs:
        write_fake_run(job, [-1500 + 100 * job.seed, -900 + 100 * job.seed], [1.0, 2.0], [300, 600])
    compare.write_report(args, jobs)
    out = tmp_path / "out" / "Pendulum-v1"
    rows = list(csv.DictReader(open(out / "evaluations.csv")))
    assert len(rows) == 8 and {r["algo"] for r in rows} == {"anq", "sac"}
    table = (out / "summary.md").read_text()
    anq_line = next(line for line in table.splitlines() if line.startswith("| anq"))
    assert "| -850 ± 50 [-900, -800] |" in anq_line  # final returns -900 and -800: mean ± std [min, max]
    assert "| 300 ± 0 [300, 300] |" in anq_line  # env steps per second: 600 steps in 2 s
    assert "mean ± std [min, max] over seeds" in table
    sac_line = next(line for line in table.splitlines() if line.startswith("| sac"))
    assert "-157 (20k, v1)" in sac_line  # the published reference column
    args = _parse(args_for(tmp_path, "--seeds", "0", "1", "--target-return", "-850"))
    compare.write_report(args, jobs)
    table = (out / "summary.md").read_text()
    assert "first eval >= -850 (steps)" in table
    anq_line = next(line for line in table.splitlines() if line.startswith("| anq"))
    assert "| 600 (1 of 2 seeds) |" in anq_line  # seed 1 reached -800 at 600 steps, seed 0 never
    assert "| -850 ± 50 [-900, -800] |" in anq_line
    assert (out / "curves_steps.png").stat().st_size > 1000
    assert sorted(p.name for p in out.glob("done_*.json")) == ["done_anq_seed0.json", "done_anq_seed1.json",
                                                             "done_sac_seed0.json", "done_sac_seed1.json"]
    assert json.loads((out / "done_anq_seed1.json").read_text()) == json.loads(jobs[2].done_file.read_text())
    assert (out / "curves_wallclock.png").stat().st_size > 1000
    # A finished run moved aside by another harness (other settings for its label on the same --runs): named, not a crash.
    moved = next(j for j in jobs if j.algo == "anq" and j.seed == 1)
    moved.status = "done"
    compare.move_aside(moved.run_dir, "other-settings")
    compare.write_report(args, jobs)
    assert moved.status == "skipped" and "moved aside" in (out / "summary.md").read_text()


def _fake_machine(model: str, torch_version: str = "2.13.0") -> dict:
    return {"cpu": {"model": model, "machine": "x86_64", "logical_cores": 2, "simd_flags": ["avx2", "fma"],
                    "flags": ["fpu", "avx2", "fma"]},
            "platform": "Linux", "kernels": {"numpy_baseline": ["X86_V2"], "numpy_dispatch": ["X86_V3"],
                                             "torch_cpu_capability": "AVX2", "faiss_compile_options": "OPTIMIZE AVX2",
                                             "faiss_simd_level": "AVX2"},
            "threads": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "torch_num_threads": 1,
                        "torch_interop_threads": 2, "faiss_omp_threads": 1, "zoo_num_threads": 1},
            "versions": {"python": "3.11.7", "numpy": "2.4.6", "torch": torch_version, "faiss": "1.16.1",
                         "stable-baselines3": "2.9.2", "rl_zoo3": "2.9.2"},
            "sb3_anq_commit": "abc123"}


def test_machine_record_is_measured_in_the_jobs_environment():
    """machine_info runs the job's interpreter with the job's thread settings and reports what it finds there."""
    import platform

    import faiss
    import numpy
    import rl_zoo3
    import stable_baselines3
    import torch

    compare._MACHINE_CACHE.clear()
    for threads in (1, 2):
        machine = compare.machine_info(threads)
        assert "error" not in machine, machine
        assert machine["threads"] == {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
                                      "torch_num_threads": threads, "faiss_omp_threads": threads,
                                      "torch_interop_threads": machine["threads"]["torch_interop_threads"],
                                      "zoo_num_threads": threads}
        versions = machine["versions"]
        assert versions["python"] == platform.python_version()
        assert versions["numpy"] == numpy.__version__ and versions["torch"] == torch.__version__
        assert versions["faiss"] == faiss.__version__ and versions["stable-baselines3"] == stable_baselines3.__version__
        assert versions["rl_zoo3"] == rl_zoo3.__version__ and versions["sb3-anq"] == __import__("sb3_anq").__version__
        cpu = machine["cpu"]
        if Path("/proc/cpuinfo").exists():
            cpuinfo = Path("/proc/cpuinfo").read_text()
            models = [line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.startswith("model name")]
            assert not models or cpu["model"] == models[0]
            assert cpu["flags"] and set(cpu["simd_flags"]) <= set(cpu["flags"])
        assert machine["kernels"]["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        assert machine["kernels"]["faiss_compile_options"] == faiss.get_compile_options().strip()
    assert compare.machine_info(1) is not compare.machine_info(1)  # a copy per job, probed once


def test_done_json_and_summary_say_which_machine(tmp_path):
    args = _parse(args_for(tmp_path, "--seeds", "0", "1"))
    jobs = {(j.algo, j.seed): j for j in compare.build_jobs(args)}
    # finish() writes what start() measured into done.json
    job = jobs[("anq", 0)]
    job.run_dir.mkdir(parents=True)
    (job.run_dir / "timing.json").write_text(json.dumps({"timesteps": 600, "train_seconds": 2.0}))
    job.process, job.started, job.machine = type("Done", (), {"returncode": 0})(), 0.0, _fake_machine("CPU A")
    compare.finish(job)
    assert json.loads(job.done_file.read_text())["machine"] == _fake_machine("CPU A")
    shutil.rmtree(job.run_dir)

    write_fake_run(jobs[("anq", 0)], [-1500, -900], [1.0, 2.0], [300, 600], _fake_machine("CPU A"))
    write_fake_run(jobs[("sac", 0)], [-1500, -900], [1.0, 2.0], [300, 600], _fake_machine("CPU A"))
    write_fake_run(jobs[("anq", 1)], [-1500, -800], [1.0, 2.0], [300, 600], _fake_machine("CPU B", "2.12.0"))
    write_fake_run(jobs[("sac", 1)], [-1500, -800], [1.0, 2.0], [300, 600])  # an old run: no record
    compare.write_report(args, list(jobs.values()))
    table = (tmp_path / "out" / "Pendulum-v1" / "summary.md").read_text()
    lines = table.splitlines()
    assert next(line for line in lines if line.startswith("| algo")).endswith("| published (RL Zoo) | machine |")
    anq_line = next(line for line in lines if line.startswith("| anq"))
    sac_line = next(line for line in lines if line.startswith("| sac"))
    assert anq_line.endswith("| M1 ×1, M2 ×1 |") and sac_line.endswith("| M1 ×1, not recorded ×1 |")
    assert "### Machines" in table and "only means over seeds compare across machines" in table
    m1 = next(line for line in lines if line.startswith("- **M1**"))
    m2 = next(line for line in lines if line.startswith("- **M2**"))
    assert m1.startswith("- **M1** (anq seed 0; sac seed 0): CPU A (x86_64, 2 logical cores; SIMD flags avx2 fma)")
    assert "torch AVX2" in m1 and "faiss AVX2 (OPTIMIZE AVX2)" in m1 and "sb3-anq commit abc123" in m1
    for text in ("OMP_NUM_THREADS=1", "MKL_NUM_THREADS=1", "torch 1 (interop 2)", "faiss 1", "zoo --num-threads 1",
                 "python 3.11.7", "numpy 2.4.6", "torch 2.13.0", "faiss 1.16.1", "stable-baselines3 2.9.2", "rl_zoo3 2.9.2"):
        assert text in m1, text
    assert m2.startswith("- **M2** (anq seed 1): CPU B") and "torch 2.12.0" in m2
    assert "- not recorded (sac seed 1): run before" in table


def test_sweep_through_the_zoo_with_a_failure_and_equal_wall_clock(tmp_path):
    """Real jobs through rl_zoo3.train: anq trains, sac gets anq's wall-clock, a broken ppo job fails alone."""
    cmd = [sys.executable, "-m", "benchmarks.compare", *args_for(tmp_path), "--algos", "anq", "sac", "ppo",
           "--match-wall-clock", "sac=anq", "--hyperparams", "anq:train_freq:300", "anq:gradient_steps:2",
           "ppo:no_such_param:1", "--jobs", "2"]
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "FAILED ppo Pendulum-v1 seed 0" in result.stdout
    assert "no_such_param" in result.stdout
    run = tmp_path / "runs" / "Pendulum-v1"
    anq = json.loads((run / "anq" / "seed0" / "done.json").read_text())["summary"]
    sac = json.loads((run / "sac" / "seed0" / "done.json").read_text())["summary"]
    assert anq["timesteps"] == 600 and not anq["stopped_by_budget"]
    assert sac["stopped_by_budget"] and sac["time_budget"] == pytest.approx(anq["train_seconds"], abs=1e-3)
    assert sac["train_seconds"] >= anq["train_seconds"]
    for algo in ("anq", "sac"):  # each job's machine, measured in its own environment (one thread)
        machine = json.loads((run / algo / "seed0" / "done.json").read_text())["machine"]
        assert machine["threads"]["OMP_NUM_THREADS"] == "1" and machine["threads"]["torch_num_threads"] == 1
        assert machine["threads"]["faiss_omp_threads"] == 1 and machine["threads"]["zoo_num_threads"] == 1
        assert machine["cpu"]["model"] and {"python", "numpy", "torch", "faiss", "stable-baselines3", "rl_zoo3"} <= set(machine["versions"])
    timing = list(csv.DictReader(open(run / "anq" / "seed0" / "timing.csv")))
    assert [int(r["timestep"]) for r in timing] == [300, 600]
    table = (tmp_path / "out" / "Pendulum-v1" / "summary.md").read_text()
    assert "ppo Pendulum-v1 seed 0: failed" in table
    assert "- **M1** (anq seed 0; sac seed 0): " in table
    # The results folder is traceable on its own: each job's record (with the commit) and the zoo's config.yml.
    out = tmp_path / "out" / "Pendulum-v1"
    assert "sb3_anq_commit" in json.loads((out / "done_anq_seed0.json").read_text())["machine"]
    from benchmarks.provenance import load_config

    config = load_config(out / "config_anq_seed0.yml")
    assert config["train_freq"] == 300 and config["gradient_steps"] == 2  # the entry with -params applied
    assert (out / "config_sac_seed0.yml").exists() and not (out / "done_ppo_seed0.json").exists()
    # Running it again resumes: nothing left to do but the failed job.
    again = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert "2 of 3 jobs already done" in again.stdout


def _parse(argv: list[str]):
    return compare.parse_args(argv)


def test_overlay_plots_several_comparisons(tmp_path):
    from benchmarks import overlay

    for folder, offset in (("a", 0.0), ("b", 100.0)):
        (tmp_path / folder / "Pendulum-v1").mkdir(parents=True)
        with open(tmp_path / folder / "Pendulum-v1" / "evaluations.csv", "w") as f:
            f.write("algo,seed,timestep,train_seconds,mean_return,std_return,n_episodes\n")
            for seed in (0, 1):
                f.write(f"anq,{seed},1000,1.0,{-900 + offset},1.0,10\nanq,{seed},2000,2.0,{-500 + offset},1.0,10\n")
    out = tmp_path / "overlay"
    overlay.main(["--env", "Pendulum-v1", "--runs", f"first={tmp_path / 'a'}", f"second={tmp_path / 'b'}:anq",
                  "--out", str(out)])
    assert (out / "curves_steps.png").stat().st_size > 0 and (out / "curves_wallclock.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="no rows for algo 'sac'"):
        overlay.main(["--env", "Pendulum-v1", "--runs", f"x={tmp_path / 'a'}:sac", "--out", str(out)])
    with pytest.raises(SystemExit, match="evaluations.csv"):
        overlay.main(["--env", "Hopper-v4", "--runs", f"x={tmp_path / 'a'}", "--out", str(out)])

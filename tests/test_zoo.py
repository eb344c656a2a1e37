"""
The RL Zoo commands a user types, run as subprocesses with tiny budgets: train (zoo log layout,
checkpoints, evaluations, tensorboard, progress bar, VecNormalize), enjoy, record_video, continue
training, the `rl_zoo3` console script, -optimize, and distributed tuning with two workers on a
journal file and on a PostgreSQL server that this module starts. Plus the start-up hook itself:
no torch at interpreter start, a broken install is harmless, the search space and anq.yml.

The hook must be installed in the interpreter running the tests (`pip install -e ".[zoo,test]"`).
Where the machine lacks EGL or PostgreSQL the tests that need them are skipped, except in CI
(`SB3_ANQ_CI=1`, set by .ci/run, which installs both), where a skip would hide a gap.
"""

from __future__ import annotations

import ctypes.util
import glob
import inspect
import os
import pathlib
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import zipfile

import numpy as np
import pytest
import yaml

optuna = pytest.importorskip("optuna")
pytest.importorskip("rl_zoo3")

from stable_baselines3.common.noise import NormalActionNoise  # noqa: E402

from sb3_anq import ANQ  # noqa: E402
from sb3_anq.zoo import hyperparams_path  # noqa: E402
from sb3_anq.memory import KeyValueMemory  # noqa: E402
from sb3_anq.common.noise import DEFAULT_SIGMA  # noqa: E402
from sb3_anq.zoo.hyperparams_opt import convert_anq_params, sample_anq_params  # noqa: E402

IN_CI = os.environ.get("SB3_ANQ_CI") == "1"
# Tiny ANQ: a learning phase every 500 steps on a small encoder.
TINY = ["train_freq:500", "buffer_size:5000", "gradient_steps:5", "batch_size:64",
        "policy_kwargs:dict(net_arch=[32, 32], embedding_dim=16)"]
TINY_TUNING = ["buffer_size:5000", "gradient_steps:5", "batch_size:64",
               "policy_kwargs:dict(net_arch=[32, 32])"]


def skip_or_fail(reason: str) -> None:
    if IN_CI:
        pytest.fail(f"{reason} (CI installs it: see .ci/run)")
    pytest.skip(reason)


#: The tree these tests belong to: the zoo's processes import sb3_anq from it, as this process does.
SOURCE_ROOT = str(pathlib.Path(__file__).resolve().parents[1])


def zoo_env(**extra: str) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    return {**env, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": SOURCE_ROOT, **extra}


def run(command: list[str], cwd: pathlib.Path, timeout: float = 240, env: dict[str, str] | None = None
        ) -> subprocess.CompletedProcess:
    result = subprocess.run(command, cwd=cwd, env=env or zoo_env(), capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, (
        f"`{' '.join(command)}` exited with {result.returncode}\n--- stdout\n{result.stdout[-4000:]}"
        f"\n--- stderr\n{result.stderr[-4000:]}"
    )
    return result


def zoo(*args: str, cwd: pathlib.Path, **kwargs) -> subprocess.CompletedProcess:
    return run([sys.executable, "-m", *args], cwd, **kwargs)


def memory_rows(model_zip: pathlib.Path) -> int:
    with zipfile.ZipFile(model_zip) as archive:
        assert "anq_memory.npz" in archive.namelist(), f"{model_zip} carries no memory"
    return len(ANQ.load(model_zip).memory)


# ---------------------------------------------------------------------------------------- training
@pytest.fixture(scope="module")
def hopper_run(tmp_path_factory) -> tuple[pathlib.Path, subprocess.CompletedProcess]:
    """One zoo training run that the enjoy, video and continue-training tests reuse."""
    workdir = tmp_path_factory.mktemp("zoo")
    result = zoo(
        "rl_zoo3.train", "--algo", "anq", "--env", "Hopper-v4", "-n", "1500", "--seed", "0",
        "--eval-freq", "500", "--eval-episodes", "2", "--save-freq", "1000", "-tb", "tb", "--progress",
        "-params", *TINY, "normalize:True",
        cwd=workdir,
    )
    return workdir, result


def test_train_writes_the_zoo_layout(hopper_run):
    workdir, result = hopper_run
    run_dir = workdir / "logs" / "anq" / "Hopper-v4_1"
    # The default lookup found this project's anq.yml (no -conf).
    assert f"Loading hyperparameters from: {hyperparams_path()}" in result.stdout
    config = yaml.load((run_dir / "Hopper-v4" / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert config["train_freq"] == 500 and config["buffer_size"] == 5000  # -params overrides
    assert config["learning_rate"] == pytest.approx(3e-4) and config["n_neighbors"] == 10  # from anq.yml
    args = yaml.load((run_dir / "Hopper-v4" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["algo"] == "anq" and args["n_timesteps"] == 1500
    assert (run_dir / "Hopper-v4" / "vecnormalize.pkl").is_file()

    model = ANQ.load(run_dir / "Hopper-v4.zip")
    assert model.num_timesteps == 1500 and len(model.memory) == 1500 and model.memory.is_indexed
    assert model.train_freq.frequency == 500 and model.n_neighbors == 10
    # A checkpoint carries the memory: SB3 calls callbacks after env.step and before storing that
    # step's transition, so the checkpoint at step 1000 holds 999 rows (as a SAC checkpoint would).
    assert memory_rows(run_dir / "rl_model_1000_steps.zip") == 999
    assert (run_dir / "best_model.zip").is_file()
    evaluations = np.load(run_dir / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [500, 1000, 1500]
    assert evaluations["results"].shape == (3, 2)
    assert glob.glob(str(workdir / "tb" / "Hopper-v4" / "ANQ_1" / "events.out.tfevents.*"))
    assert "1,500/1,500" in result.stdout + result.stderr  # --progress
    # The run ends with its verdict: an evaluation on --eval-episodes episodes and the task's reference.
    assert "ANQ on Hopper-v4 after 1,500 steps" in result.stdout
    assert "over 2 deterministic episodes (a random policy: " in result.stdout
    assert "gymnasium counts Hopper-v4 solved at 3800; an episode lasts at most 1000 steps)" in result.stdout
    # ... and says how much of the run its learning phases covered (train_freq 500: at 500, 1000, 1500).
    assert "3 learning phases, the last at the budget's last step" in result.stdout


def test_enjoy_plays_the_trained_agent(hopper_run):
    workdir, _ = hopper_run
    result = zoo("rl_zoo3.enjoy", "--algo", "anq", "--env", "Hopper-v4", "-f", "logs/", "--no-render", "-n", "400",
                 cwd=workdir)
    assert "logs/anq/Hopper-v4_1/Hopper-v4.zip" in result.stdout
    assert "Loading running average" in result.stdout  # the VecNormalize statistics of training
    episodes = [line for line in result.stdout.splitlines() if line.startswith("Episode Reward:")]
    assert episodes, result.stdout[-2000:]
    assert "Mean reward:" in result.stdout


def test_record_video_offscreen(hopper_run):
    if ctypes.util.find_library("EGL") is None:
        skip_or_fail("no EGL library for MuJoCo offscreen rendering (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0)")
    workdir, _ = hopper_run
    env = zoo_env()
    for name in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY"):
        env.pop(name, None)  # as on a headless machine, with nothing set by the user
    zoo("rl_zoo3.record_video", "--algo", "anq", "--env", "Hopper-v4", "-f", "logs/", "-n", "40", "-o", "videos",
        cwd=workdir, env=env)
    videos = list((workdir / "videos").glob("final-model-anq-Hopper-v4-*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_continue_training(hopper_run):
    workdir, _ = hopper_run
    result = zoo("rl_zoo3.train", "--algo", "anq", "--env", "Hopper-v4", "-n", "500", "--seed", "1", "--eval-freq", "-1",
        "-i", "logs/anq/Hopper-v4_1/Hopper-v4.zip", "-params", *TINY, "normalize:True",
        cwd=workdir)
    continued = ANQ.load(workdir / "logs" / "anq" / "Hopper-v4_2" / "Hopper-v4.zip")
    # The memory of the first run plus the 500 new steps, and the encoder it was loaded with.
    assert len(continued.memory) == 2000
    # The verdict counts this run's own phase (the one at its 500th step), not the first run's three.
    assert "; 1 learning phase, the last at the budget's last step" in result.stdout
    assert continued.policy.net_arch == [32, 32]
    first = ANQ.load(workdir / "logs" / "anq" / "Hopper-v4_1" / "Hopper-v4.zip")
    keys = first.memory.live_keys()
    assert np.array_equal(continued.memory.get(keys)["observation"], first.memory.get(keys)["observation"])


def test_resume_from_a_checkpoint_gets_that_checkpoints_memory(tmp_path):
    # --save-replay-buffer writes the run's final memory (1,200 rows) beside the checkpoints.
    zoo("rl_zoo3.train", "--algo", "anq", "--env", "Pendulum-v1", "-n", "1200", "--seed", "0", "--eval-episodes", "0",
        "--save-freq", "500", "--save-replay-buffer", "-params", *TINY, cwd=tmp_path)
    first = tmp_path / "logs" / "anq" / "Pendulum-v1_1"
    assert (first / "replay_buffer.pkl").is_file() and not list(first.glob(".replay_buffer.tmp-*"))  # atomic write

    def resume(model: str, steps: int) -> tuple[str, ANQ]:
        result = zoo("rl_zoo3.train", "--algo", "anq", "--env", "Pendulum-v1", "-n", str(steps), "--seed", "1",
                     "--eval-episodes", "0", "-i", str(first / model), "-params", *TINY, cwd=tmp_path)
        latest = max((tmp_path / "logs" / "anq").glob("Pendulum-v1_*"), key=lambda p: int(p.name.rsplit("_", 1)[1]))
        return result.stdout + result.stderr, ANQ.load(latest / "Pendulum-v1.zip")

    # The checkpoint at step 500 holds 499 rows: the final pickle is refused, with why.
    output, resumed = resume("rl_model_500_steps.zip", 300)
    assert "ignored" in output and "replay_buffer.pkl: it holds 1200 rows" in output and "499" in output
    checkpoint = ANQ.load(first / "rl_model_500_steps.zip")
    assert len(resumed.memory) == 499 + 300
    keys = checkpoint.memory.live_keys()
    assert np.array_equal(resumed.memory.get(keys)["observation"], checkpoint.memory.get(keys)["observation"])
    # The final model and its own pickle agree.
    output, resumed = resume("Pendulum-v1.zip", 100)
    assert "holds the same 1200 rows" in output and len(resumed.memory) == 1300
    # A pickle cut short (a kill while the zoo wrote it, before this plugin wrote it atomically): one warning.
    pickle_path = first / "replay_buffer.pkl"
    pickle_path.write_bytes(pickle_path.read_bytes()[:1000])
    output, resumed = resume("rl_model_500_steps.zip", 100)
    assert f"ignored {pickle_path}: it cannot be read" in output and "Traceback" not in output
    assert len(resumed.memory) == 599


def test_console_script(tmp_path):
    script = shutil.which("rl_zoo3", path=str(pathlib.Path(sys.executable).parent))
    assert script is not None, "the rl_zoo3 console script is not installed next to this Python"
    # With the zoo's own exploration noise settings: the zoo builds an action_noise, ANQ uses it.
    run([script, "train", "--algo", "anq", "--env", "Pendulum-v1", "-n", "600", "--eval-freq", "-1",
         "-params", *TINY, "noise_type:'normal'", "noise_std:0.3"], tmp_path)
    model_zip = tmp_path / "logs" / "anq" / "Pendulum-v1_1" / "Pendulum-v1.zip"
    assert memory_rows(model_zip) == 600
    noise = ANQ.load(model_zip).action_noise
    assert isinstance(noise, NormalActionNoise) and np.allclose(noise._sigma, 0.3)


# ---------------------------------------------------------------------------------------- tuning
def tuning_command(*extra: str, seed: int = 0) -> list[str]:
    return ["rl_zoo3.train", "--algo", "anq", "--env", "Pendulum-v1", "-optimize", "--n-timesteps", "1000",
            "--eval-episodes", "1", "--n-startup-trials", "1", "--no-optim-plots", "--seed", str(seed),
            *extra, "-params", *TINY_TUNING]


def check_trials(trials: list, n: int) -> None:
    assert len(trials) == n
    for trial in trials:
        assert trial.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED), trial
        assert {"n_neighbors", "noise_std", "embedding_dim", "learning_rate", "one_minus_gamma", "train_freq",
                "q_tolerance", "ef_search"} <= set(trial.params)
        assert trial.user_attrs["n_timesteps"] == 1000
        # train_freq is capped at budget / 4 so that 4 learning phases fit, but not below 500 steps.
        assert trial.params["train_freq"] == 500


def test_optimize(tmp_path):
    result = zoo(*tuning_command("--n-trials", "2"), cwd=tmp_path)
    assert "Best trial:" in result.stdout
    reports = list((tmp_path / "logs" / "anq").glob("report_Pendulum-v1_2-trials-1000-tpe-median_*.pkl"))
    assert len(reports) == 1
    import pickle

    study = pickle.loads(reports[0].read_bytes())
    check_trials(study.trials, 2)
    assert reports[0].with_suffix(".csv").is_file()


def run_two_workers(storage: str, study_name: str, cwd: pathlib.Path) -> None:
    commands = [[sys.executable, "-m", *tuning_command("--n-trials", "1", "--storage", storage, "--study-name",
                                                       study_name, seed=seed)] for seed in (1, 2)]
    workers = [subprocess.Popen(command, cwd=cwd, env=zoo_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True) for command in commands]
    for worker in workers:
        output, _ = worker.communicate(timeout=300)
        assert worker.returncode == 0, output[-4000:]
        assert "Best trial:" in output


def test_distributed_tuning_journal_file(tmp_path):
    storage = str(tmp_path / "optuna" / "anq-pendulum.log")
    run_two_workers(storage, "anq-pendulum", tmp_path)
    journal = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    study = optuna.load_study(study_name="anq-pendulum", storage=journal)
    check_trials(study.trials, 2)
    # Train with a trial's parameters (the zoo's --trial-id goes through HYPERPARAMS_CONVERTER). The zoo
    # itself ignores --trial-id 0 (`if ... and self.trial_id:`); for ANQ the plugin loads it too.
    for trial_id in (0, 1):
        zoo("rl_zoo3.train", "--algo", "anq", "--env", "Pendulum-v1", "-n", "500", "--eval-freq", "-1",
            "--eval-episodes", "0", "--storage", storage, "--study-name", "anq-pendulum", "--trial-id", str(trial_id),
            "-params", "buffer_size:5000", "gradient_steps:5", "batch_size:64", cwd=tmp_path)
        # (-optimize also made run folders, one per worker: the trained model is in the latest.)
        runs = sorted((tmp_path / "logs" / "anq").glob("Pendulum-v1_*"), key=lambda p: int(p.name.rsplit("_", 1)[1]))
        model = ANQ.load(runs[-1] / "Pendulum-v1.zip")
        trial = study.trials[trial_id].params
        assert model.n_neighbors == trial["n_neighbors"] and model.memory.ef_search == trial["ef_search"]
        assert np.isclose(model.action_noise.sigma[0], trial["noise_std"])
        assert model.gamma == pytest.approx(1 - trial["one_minus_gamma"])
        assert model.policy.embedding_dim == trial["embedding_dim"]


#: Restarts the server of ``postgres_url`` (``restart(down_seconds)``), while the fixture is up.
POSTGRES_RESTART: list = []


@pytest.fixture(scope="module")
def postgres_url():
    """A throw-away PostgreSQL server on 127.0.0.1 (run as the `postgres` user when we are root)."""
    try:
        import psycopg2  # noqa: F401
    except ImportError:
        skip_or_fail("no PostgreSQL driver (pip install psycopg2-binary)")
    binaries = sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(pathlib.Path(p).parent.name))
    bindir = binaries[-1] if binaries else (os.path.dirname(shutil.which("initdb") or "") or None)
    if bindir is None or not os.path.exists(os.path.join(bindir, "pg_ctl")):
        skip_or_fail("no PostgreSQL server binaries (Debian: postgresql)")
    datadir = tempfile.mkdtemp(prefix="sb3-anq-pg-")  # under /tmp, which the postgres user can reach
    as_user: list[str] = []
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root
        as_user = ["runuser", "-u", "postgres", "--"]
        shutil.chown(datadir, user="postgres")
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    pgdata = os.path.join(datadir, "data")
    logfile = os.path.join(datadir, "server.log")

    def pg(*args: str) -> None:
        result = subprocess.run([*as_user, *args], capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, f"{args[0]} failed:\n{result.stdout}\n{result.stderr}"

    pg(os.path.join(bindir, "initdb"), "-D", pgdata, "-U", "postgres", "-A", "trust", "--no-sync")
    pg(os.path.join(bindir, "pg_ctl"), "-D", pgdata, "-l", logfile, "-w", "-t", "60",
       "-o", f"-c listen_addresses=127.0.0.1 -p {port} -k {datadir} -c fsync=off", "start")
    def restart(down_seconds: float) -> None:  # the server stopped for a while, as in a restart
        pg(os.path.join(bindir, "pg_ctl"), "-D", pgdata, "-m", "fast", "-w", "stop")
        time.sleep(down_seconds)
        pg(os.path.join(bindir, "pg_ctl"), "-D", pgdata, "-l", logfile, "-w", "-t", "60",
           "-o", f"-c listen_addresses=127.0.0.1 -p {port} -k {datadir} -c fsync=off", "start")

    POSTGRES_RESTART.append(restart)
    try:
        yield f"postgresql+psycopg2://postgres@127.0.0.1:{port}/postgres"
    finally:
        POSTGRES_RESTART.clear()
        subprocess.run([*as_user, os.path.join(bindir, "pg_ctl"), "-D", pgdata, "-m", "immediate", "-w", "stop"],
                       capture_output=True, timeout=60)
        shutil.rmtree(datadir, ignore_errors=True)


def test_distributed_tuning_postgresql(tmp_path, postgres_url):
    # As for several machines: create the study once, then start the workers on it.
    optuna.create_study(study_name="anq-pendulum", storage=postgres_url, direction="maximize")
    run_two_workers(postgres_url, "anq-pendulum", tmp_path)
    study = optuna.load_study(study_name="anq-pendulum", storage=postgres_url)
    check_trials(study.trials, 2)
    assert {trial.number for trial in study.trials} == {0, 1}


# A heartbeat every second, dead after 4 s without one: a killed worker's trial is noticed quickly.
FAST_HEARTBEAT = {"SB3_ANQ_HEARTBEAT_INTERVAL": "1", "SB3_ANQ_HEARTBEAT_GRACE": "4"}


def kill_mid_trial_then_restart(storage: str, open_storage, cwd: pathlib.Path) -> subprocess.CompletedProcess:
    """
    Start a worker on a one-trial study, SIGKILL it while its trial runs (after its first heartbeat),
    then run the same command again; return the restarted worker's result.
    """
    command = [sys.executable, "-m", *tuning_command("--max-total-trials", "1", "--storage", storage,
                                                     "--study-name", "anq-kill")]
    worker = subprocess.Popen(command, cwd=cwd, env=zoo_env(**FAST_HEARTBEAT), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    try:
        while True:
            assert worker.poll() is None, "the worker ended before it could be killed mid-trial"
            assert time.monotonic() < deadline, "the worker started no trial in 240 s"
            try:
                trials = optuna.load_study(study_name="anq-kill", storage=open_storage()).trials
            except KeyError:  # no study yet
                trials = []
            if any(trial.state == optuna.trial.TrialState.RUNNING for trial in trials):
                break
            time.sleep(0.2)
        time.sleep(1.5)  # past the first heartbeat, into the trial's learning
    finally:
        worker.kill()
        worker.wait()
    study = optuna.load_study(study_name="anq-kill", storage=open_storage())
    assert [trial.state for trial in study.trials] == [optuna.trial.TrialState.RUNNING]  # the zombie
    return run(command, cwd, env=zoo_env(**FAST_HEARTBEAT), timeout=300)


def check_killed_trial_was_retried(study: optuna.Study) -> None:
    """One finished trial, the killed one failed, and the finished one ran the killed one's parameters."""
    states = [trial.state for trial in study.trials]
    assert states[0] == optuna.trial.TrialState.FAIL and optuna.trial.TrialState.RUNNING not in states, states
    finished = [trial for trial in study.trials if trial.state in (optuna.trial.TrialState.COMPLETE,
                                                                    optuna.trial.TrialState.PRUNED)]
    assert len(finished) == 1
    assert finished[0].system_attrs["failed_trial"] == 0 and finished[0].params == study.trials[0].params


def test_a_killed_worker_leaves_no_zombie_trial_journal_file(tmp_path):
    storage = str(tmp_path / "optuna" / "anq-kill.log")

    def journal():
        return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))

    (tmp_path / "optuna").mkdir()
    os.symlink(storage, storage + ".lock")  # as if a writer had been killed holding the journal's lock
    started = time.monotonic()
    result = kill_mid_trial_then_restart(storage, journal, tmp_path)
    assert "taking longer than 10.0 seconds to acquire the lock" not in result.stderr, "the stale lock cost > 10 s"
    assert not os.path.lexists(storage + ".lock")
    check_killed_trial_was_retried(optuna.load_study(study_name="anq-kill", storage=journal()))
    assert time.monotonic() - started < 400


def test_a_killed_worker_leaves_no_zombie_trial_postgresql(tmp_path, postgres_url):
    optuna.create_study(study_name="anq-kill", storage=postgres_url, direction="maximize")
    kill_mid_trial_then_restart(postgres_url, lambda: postgres_url, tmp_path)
    check_killed_trial_was_retried(optuna.load_study(study_name="anq-kill", storage=postgres_url))


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_journal_heartbeat_staleness(tmp_path):
    """A running trial is stale when its worker is gone from this host, or silent past the grace period."""
    from sb3_anq.zoo import tuning

    storage = tuning.make_storage(str(tmp_path / "study.log"))
    study = optuna.create_study(storage=storage)
    trial = study.ask()
    storage.record_heartbeat(trial._trial_id)
    assert storage._get_stale_trial_ids(study._study_id) == []  # this process: alive
    beat = dict(study.trials[0].system_attrs[tuning.HEARTBEAT_KEY])
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    storage.set_trial_system_attr(trial._trial_id, tuning.HEARTBEAT_KEY, {**beat, "pid": int(dead.stdout)})
    assert storage._get_stale_trial_ids(study._study_id) == [trial._trial_id]  # its process is gone
    elsewhere = {**beat, "host": "another-host", "time": time.time() - 10}
    storage.set_trial_system_attr(trial._trial_id, tuning.HEARTBEAT_KEY, elsewhere)
    assert storage._get_stale_trial_ids(study._study_id) == []  # another host, within the grace period
    storage.set_trial_system_attr(trial._trial_id, tuning.HEARTBEAT_KEY, {**elsewhere, "time": time.time() - 1000})
    assert storage._get_stale_trial_ids(study._study_id) == [trial._trial_id]  # silent too long
    # A retried trial carries the record of the trial it retries: that record is not its heartbeat.
    retry = study.ask()
    storage.set_trial_system_attr(retry._trial_id, tuning.HEARTBEAT_KEY, {**beat, "pid": int(dead.stdout)})
    assert retry._trial_id not in storage._get_stale_trial_ids(study._study_id)


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_a_study_full_of_running_trials_waits_for_their_heartbeat(tmp_path, monkeypatch, capsys):
    """Before the zoo counts trials against --max-total-trials, a silent running trial gets its grace period."""
    from sb3_anq.zoo import tuning

    for name, value in FAST_HEARTBEAT.items():
        monkeypatch.setenv(name, value)
    storage = tuning.make_storage(str(tmp_path / "study.log"))
    study = optuna.create_study(storage=storage)
    trial = study.ask()
    beat = {"trial_id": trial._trial_id, "time": time.time() - 2, "host": "another-host", "pid": 1, "start": None}
    storage.set_trial_system_attr(trial._trial_id, tuning.HEARTBEAT_KEY, beat)  # last seen 2 s ago
    started = time.monotonic()
    tuning.recover_stale_trials(study, max_total_trials=1)
    assert 1 < time.monotonic() - started < 8  # failed once 4 s had passed without a heartbeat
    assert "waiting up to 5 s" in capsys.readouterr().err
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.FAIL, optuna.trial.TrialState.WAITING]
    assert study.trials[1].params == study.trials[0].params and study.trials[1].system_attrs["failed_trial"] == 0


# ---------------------------------------------------------------------------------------- the hook
def python(code: str, **env: str) -> subprocess.CompletedProcess:
    # Run outside the source tree: `-c` puts the working directory first on sys.path.
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env=zoo_env(**env), cwd=tempfile.gettempdir())


def test_hook_is_installed_and_imports_no_torch_at_start_up():
    result = python("import sys; print(any(getattr(f, 'sb3_anq_zoo_hook', False) for f in sys.meta_path));"
                    "print(sorted(m for m in ('torch', 'sb3_anq', 'rl_zoo3', 'numpy') if m in sys.modules))")
    assert result.returncode == 0 and result.stderr == ""
    assert result.stdout.split("\n")[:2] == ["True", "[]"], "the hook is not installed (reinstall sb3-anq)"


def test_zoo_sees_anq_and_the_search_space():
    result = python("import rl_zoo3.exp_manager as e, rl_zoo3.hyperparams_opt as h, rl_zoo3.utils as u;"
                    "print(u.ALGOS['anq'].__name__, h.HYPERPARAMS_SAMPLER['anq'].__name__,"
                    " h.HYPERPARAMS_CONVERTER['anq'].__name__, u.__loader__.__class__.__name__)")
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["ANQ", "sample_anq_params", "convert_anq_params", "SourceFileLoader"]


def test_a_broken_install_does_not_break_python(tmp_path):
    # A hook module that raises, shadowing the installed one: `python` must start silently.
    (tmp_path / "_sb3_anq_zoo_hook.py").write_text("raise RuntimeError('broken hook')\n")
    result = python("print('ok')", PYTHONPATH=str(tmp_path))
    assert (result.returncode, result.stdout, result.stderr) == (0, "ok\n", "")
    # A broken sb3_anq: the zoo still works for its own algorithms and says why `anq` is missing.
    broken = tmp_path / "broken"
    (broken / "sb3_anq" / "zoo").mkdir(parents=True)
    (broken / "sb3_anq" / "__init__.py").write_text("raise ImportError('simulated broken install')\n")
    result = python("import rl_zoo3.utils as u; print('sac' in u.ALGOS, 'anq' in u.ALGOS)", PYTHONPATH=str(broken))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "True False"
    assert "sb3-anq could not register ANQ with the RL Zoo" in result.stderr
    assert "simulated broken install" in result.stderr


# ---------------------------------------------------------------------------------------- the files
def test_search_space_caps_train_freq_by_budget_and_builds_anq():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for budget in (2_000, 100_000, 10_000_000):
        trial = study.ask()
        trial.set_user_attr("n_timesteps", budget)
        params = sample_anq_params(trial, n_actions=1, n_envs=1, additional_args={})
        assert 500 <= params["train_freq"] <= max(500, min(40_000, budget // 4))
        assert 0.9 <= params["gamma"] < 1.0
        reloaded = convert_anq_params(trial.params)  # what --trial-id reloads: noise_std stays the zoo's key
        assert np.isclose(reloaded.pop("noise_std"), params["action_noise"].sigma[0])
        assert reloaded == {name: value for name, value in params.items() if name != "action_noise"}
        model = ANQ("MlpPolicy", "Pendulum-v1", buffer_size=1_000, batch_size=64, **params)
        assert model.policy.embedding_dim == params["policy_kwargs"]["embedding_dim"]
        assert model.n_neighbors == params["n_neighbors"]
        assert model.memory.ef_search == params["replay_buffer_kwargs"]["ef_search"]
        assert model.action_noise.sigma[0] == params["action_noise"].sigma[0]
        study.tell(trial, 0.0)
    for _ in range(50):  # a search keeps only ef_search candidates: never fewer than the neighbours asked for
        trial = study.ask()
        params = sample_anq_params(trial)
        assert params["replay_buffer_kwargs"]["ef_search"] >= params["n_neighbors"], params
        study.tell(trial, 0.0)


ZOO_KEYS = {"n_timesteps", "policy", "env_wrapper", "normalize", "n_envs", "noise_type", "noise_std", "frame_stack",
            "callback", "vec_env_wrapper", "monitor_kwargs", "env_kwargs"}
#: The plugin's own key (sb3_anq.zoo.registration.zoo_action_noise): ANQ's noise decays to this sigma.
PLUGIN_KEYS = {"noise_std_final"}
TASKS = ["Hopper", "Walker2d", "HalfCheetah", "Ant", "Swimmer", "InvertedPendulum", "InvertedDoublePendulum",
         "Reacher", "Humanoid"]


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_hyperparams_file(preset):
    entries = yaml.safe_load(hyperparams_path(preset).read_text())
    expected = {f"{task}-v{version}" for task in TASKS for version in (4, 5)} | {"Pendulum-v1",
                                                                                 "MountainCarContinuous-v0"}
    assert expected <= set(entries)
    anq_arguments = set(inspect.signature(ANQ).parameters)
    for env_id, entry in entries.items():
        assert {"n_timesteps", "policy"} <= set(entry), env_id
        unknown = set(entry) - anq_arguments - ZOO_KEYS - PLUGIN_KEYS
        assert not unknown, f"{env_id}: not ANQ arguments: {unknown}"
    if preset == "paper":  # every task with the paper's settings, which are the ANQ defaults
        defaults = {name: p.default for name, p in inspect.signature(ANQ).parameters.items()}
        memory_defaults = {name: p.default for name, p in inspect.signature(KeyValueMemory).parameters.items()}
        for env_id, entry in entries.items():
            for name in ("learning_rate", "batch_size", "buffer_size", "train_freq", "n_neighbors", "gradient_steps",
                         "gamma"):
                assert entry.get(name, defaults[name]) == defaults[name], (env_id, name)
            for name, value in eval(entry.get("replay_buffer_kwargs", "{}")).items():  # the zoo evaluates the string too
                assert value == memory_defaults[name], (env_id, name)
            assert entry.get("noise_std", DEFAULT_SIGMA) == DEFAULT_SIGMA, env_id
            assert set(entry) <= {"n_timesteps", "policy", "env_wrapper", "noise_std"} | set(defaults), env_id
        for task in ("Hopper", "Walker2d", "HalfCheetah", "Ant"):
            assert entries[f"{task}-v4"]["n_timesteps"] == entries[f"{task}-v5"]["n_timesteps"] == 1e7  # paper budget


@pytest.mark.parametrize("preset, name", [("default", "anq.yml"), ("paper", "anq_paper.yml")])
def test_hyperparams_file_is_in_the_installed_package_or_the_source_tree(preset, name):
    path = hyperparams_path(preset)
    package = pathlib.Path(__import__("sb3_anq").__file__).resolve().parent
    assert path in (package / "zoo" / "hyperparams" / name, package.parent / "hyperparams" / name)
    with pytest.raises(ValueError, match="unknown ANQ hyperparameter preset 'papr'"):
        hyperparams_path("papr")


def test_paper_preset_by_name(tmp_path):
    result = zoo("rl_zoo3.train", "--algo", "anq", "--env", "Pendulum-v1", "-n", "400", "--seed", "0",
                 "--eval-freq", "-1", "-conf", "paper", "-params", "train_freq:200", "buffer_size:1000",
                 "gradient_steps:2", "batch_size:64", cwd=tmp_path)
    assert f"Loading hyperparameters from: {hyperparams_path('paper')}" in result.stdout
    config = yaml.load((tmp_path / "logs" / "anq" / "Pendulum-v1_1" / "Pendulum-v1" / "config.yml").read_text(),
                       Loader=yaml.UnsafeLoader)
    config = dict(config)
    assert config["train_freq"] == 200 and config["n_neighbors"] == 10 and config["gamma"] == 0.99


def test_a_zoo_run_too_short_to_learn_says_so(tmp_path):
    # -conf paper learns every 40,000 steps: a 2,000-step run never learns, and must say so
    result = zoo("rl_zoo3.train", "--algo", "anq", "--env", "Pendulum-v1", "-n", "2000", "--seed", "0",
                 "--eval-freq", "-1", "--eval-episodes", "2", "-conf", "paper", "-params", "buffer_size:5000",
                 cwd=tmp_path)
    assert "learn() will run no learning phase" in result.stderr and "train_freq=40000" in result.stderr
    # The verdict, at the end, says it too: its return is a random agent's.
    verdict = next(line for line in result.stdout.splitlines() if line.startswith("ANQ on Pendulum-v1"))
    assert verdict.endswith("; NO learning phase ran (the first comes after train_freq=40,000 steps per env), "
                            "so the agent acted uniformly at random: raise -n or lower train_freq")


def test_the_verdict_says_which_steps_no_learning_phase_used():
    from sb3_anq.zoo.verdict import learning_note

    assert learning_note(3, 0, 500, 1) == "; 3 learning phases, the last at the budget's last step"
    # A budget of 1,200 steps with a phase every 500: the last 200 (per env, times the envs) were never learnt from.
    assert learning_note(2, 200, 500, 2) == ("; 2 learning phases, but the last 400 steps came after the last one "
                                            "(train_freq=500 per env) and no phase learnt from them")
    assert learning_note(0, 2000, 40_000, 1).startswith("; NO learning phase ran")
    # Resumed from a trained file: no phase in this run, but the agent acts from the loaded memory.
    assert "acts from the memory it was loaded with" in learning_note(0, 300, 500, 1, indexed=True)


def test_a_zoo_run_gets_one_thread_unless_it_asks_for_more(monkeypatch):
    import faiss
    import torch

    from sb3_anq.zoo.registration import set_threads

    before = torch.get_num_threads(), faiss.omp_get_max_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        torch.set_num_threads(2)
        faiss.omp_set_num_threads(2)
        set_threads(-1)  # the zoo's default: no --num-threads
        assert (torch.get_num_threads(), faiss.omp_get_max_threads()) == (1, 1)
        set_threads(2)
        assert (torch.get_num_threads(), faiss.omp_get_max_threads()) == (2, 2)
        # OMP_NUM_THREADS set: torch read it at start-up, and FAISS follows torch
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        faiss.omp_set_num_threads(1)
        set_threads(-1)
        assert (torch.get_num_threads(), faiss.omp_get_max_threads()) == (2, 2)
    finally:
        torch.set_num_threads(before[0])
        faiss.omp_set_num_threads(before[1])


def test_fast_offscreen_rendering_wrapper():
    import gymnasium as gym

    from sb3_anq.zoo.wrappers import FastOffscreenRendering

    offscreen = FastOffscreenRendering(gym.make("InvertedPendulum-v4", render_mode="rgb_array"))
    quality = offscreen.unwrapped.model.vis.quality
    assert (quality.shadowsize, quality.offsamples) == (1024, 0)
    training = FastOffscreenRendering(gym.make("InvertedPendulum-v4"))
    default = gym.make("InvertedPendulum-v4").unwrapped.model.vis.quality
    assert training.unwrapped.model.vis.quality.shadowsize == default.shadowsize
    FastOffscreenRendering(gym.make("Pendulum-v1", render_mode="rgb_array"))  # not MuJoCo: passed through


@pytest.mark.slow
def test_train_with_a_ring_turned_over_since_the_last_phase_writes_its_model(tmp_path):
    # buffer_size < train_freq: at the checkpoints and at the end no live row has an embedding.
    zoo("rl_zoo3.train", "--algo", "anq", "--env", "Pendulum-v1", "-n", "1700", "--seed", "0", "--eval-freq", "-1",
        "--save-freq", "600", "-params", "buffer_size:500", "train_freq:1000", "gradient_steps:5", "batch_size:64",
        cwd=tmp_path)
    run_dir = tmp_path / "logs" / "anq" / "Pendulum-v1_1"
    assert memory_rows(run_dir / "Pendulum-v1.zip") == 500
    assert memory_rows(run_dir / "rl_model_1200_steps.zip") == 500


def test_a_torn_journal_record_is_set_aside_and_the_study_goes_on(tmp_path, capsys):
    from sb3_anq.zoo import tuning

    path = tmp_path / "study.log"
    study = optuna.create_study(study_name="torn", storage=tuning.make_storage(str(path)))
    study.optimize(lambda trial: trial.suggest_float("x", 0, 1), n_trials=2)
    whole = path.read_bytes()
    lines = whole.count(b"\n")
    # a write cut mid-line, as a worker killed while it appended leaves it
    torn = b'{"op_code":5,"worker_id":"w","trial_id":2,"par'
    path.write_bytes(whole + torn)
    study = optuna.load_study(study_name="torn", storage=tuning.make_storage(str(path)))
    assert f"{path} line {lines + 1} was cut mid-record" in capsys.readouterr().err
    study.optimize(lambda trial: trial.suggest_float("x", 0, 1), n_trials=1)
    assert (tmp_path / "study.log.torn").read_bytes() == torn + b"\n"  # kept, not deleted
    # the same, once a writer that did not look (plain Optuna) appended a record to the cut one
    whole = path.read_bytes()
    lines = whole.count(b"\n")
    last_record = whole.splitlines(keepends=True)[-1]  # again: a no-op for the study
    path.write_bytes(whole + torn + last_record + last_record)
    with pytest.raises(ValueError):  # what Optuna alone makes of it from then on
        optuna.load_study(study_name="torn", storage=optuna.storages.JournalStorage(
            optuna.storages.journal.JournalFileBackend(str(path)))).trials
    study = optuna.load_study(study_name="torn", storage=tuning.make_storage(str(path)))
    assert f"{path} line {lines + 1} was cut mid-record" in capsys.readouterr().err
    study.optimize(lambda trial: trial.suggest_float("x", 0, 1), n_trials=1)
    states = [trial.state for trial in optuna.load_study(study_name="torn", storage=tuning.make_storage(str(path))).trials]
    assert states == [optuna.trial.TrialState.COMPLETE] * 4
    assert (tmp_path / "study.log.torn").read_bytes() == (torn + b"\n") * 2


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_the_stopping_count_waits_for_a_zombie_inside_its_grace_period(tmp_path, monkeypatch):
    """A killed worker's trial, RUNNING with a fresh heartbeat, does not end the study early: it is failed and retried."""
    from sb3_anq.zoo import tuning

    for name, value in FAST_HEARTBEAT.items():
        monkeypatch.setenv(name, value)
    counted = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED, optuna.trial.TrialState.RUNNING)
    outcomes = {}
    for callback in (optuna.study.MaxTrialsCallback, tuning.MaxTrialsWithHeartbeat):
        storage = tuning.make_storage(str(tmp_path / f"{callback.__name__}.log"))
        study = optuna.create_study(storage=storage)
        zombie = study.ask({"x": optuna.distributions.FloatDistribution(0, 1)})
        beat = {"trial_id": zombie._trial_id, "time": time.time(), "host": "another-host", "pid": 1, "start": None}
        storage.set_trial_system_attr(zombie._trial_id, tuning.HEARTBEAT_KEY, beat)  # killed just now
        study.optimize(lambda trial: trial.suggest_float("x", 0, 1), callbacks=[callback(2, states=counted)])
        outcomes[callback] = study.trials
    # Optuna's callback alone: the zombie counts as live and the study ends with it RUNNING.
    assert [t.state.name for t in outcomes[optuna.study.MaxTrialsCallback]] == ["RUNNING", "COMPLETE"]
    trials = outcomes[tuning.MaxTrialsWithHeartbeat]
    assert [t.state.name for t in trials] == ["FAIL", "COMPLETE", "COMPLETE"]
    assert trials[2].system_attrs["failed_trial"] == 0 and trials[2].params == trials[0].params


def storage_down_for(monkeypatch, calls: int) -> None:
    """The next ``calls`` sessions of Optuna's RDB storage fail as during a database restart (all, for -1)."""
    import contextlib

    import sqlalchemy.exc
    from optuna.storages._rdb import storage as rdb

    real = rdb._create_scoped_session
    left = [calls]

    @contextlib.contextmanager
    def session(*args, **kwargs):
        if left[0] != 0:
            left[0] -= 1
            error = sqlalchemy.exc.OperationalError("SELECT 1", {}, Exception("server closed the connection unexpectedly"))
            raise optuna.exceptions.StorageInternalError("An exception is raised during the commit.") from error
        with real(*args, **kwargs) as inside:
            yield inside

    monkeypatch.setattr(rdb, "_create_scoped_session", session)


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_a_database_restart_during_a_trial_is_waited_out_or_named(tmp_path, monkeypatch, capsys):
    from sb3_anq.zoo import tuning

    storage = tuning.make_storage(f"sqlite:///{tmp_path / 'study.db'}")
    study = optuna.create_study(storage=storage)

    def objective(trial):
        storage_down_for(monkeypatch, 2)  # the trial ends while the server restarts
        return trial.suggest_float("x", 0, 1)

    study.optimize(objective, n_trials=1)
    monkeypatch.undo()
    assert [t.state.name for t in study.trials] == ["COMPLETE"]
    assert "the Optuna storage does not answer" in capsys.readouterr().err
    monkeypatch.setattr(tuning, "STORAGE_RETRY_SECONDS", 1.0)

    def objective_down(trial):
        storage_down_for(monkeypatch, -1)  # and does not come back
        return trial.suggest_float("x", 0, 1)

    with pytest.raises(tuning.StorageUnavailableError, match=r"did not answer for \d+ s .*start the worker again"):
        try:
            study.optimize(objective_down, n_trials=1)
        except UnboundLocalError as error:  # Optuna's own, over ours: what optimize_with_heartbeat unwraps for the zoo
            raise error.__context__ from None


def wait_for_a_running_trial(worker: subprocess.Popen, study_name: str, storage: str) -> None:
    deadline = time.monotonic() + 240
    while True:
        assert worker.poll() is None, "the worker ended before its trial could be interrupted"
        assert time.monotonic() < deadline, "the worker started no trial in 240 s"
        try:
            trials = optuna.load_study(study_name=study_name, storage=storage).trials
        except KeyError:
            trials = []
        if any(trial.state == optuna.trial.TrialState.RUNNING for trial in trials):
            return
        time.sleep(0.2)


@pytest.mark.slow
def test_a_worker_restarted_inside_the_grace_period_finishes_the_study_postgresql(tmp_path, postgres_url):
    """The issue's case: killed 1.5 s into a trial, started again at once, --max-total-trials above the count.
    The grace period is longer than a worker's start-up, so the zombie is still live when the restarted
    worker opens the study (with FAST_HEARTBEAT's 4 s it is stale by then, and failed at once)."""
    heartbeat = {"SB3_ANQ_HEARTBEAT_INTERVAL": "2", "SB3_ANQ_HEARTBEAT_GRACE": "20"}
    optuna.create_study(study_name="anq-zombie", storage=postgres_url, direction="maximize")
    command = [sys.executable, "-m", *tuning_command("--max-total-trials", "2", "--storage", postgres_url,
                                                     "--study-name", "anq-zombie")]
    worker = subprocess.Popen(command, cwd=tmp_path, env=zoo_env(**heartbeat), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        wait_for_a_running_trial(worker, "anq-zombie", postgres_url)
        time.sleep(1.5)
    finally:
        worker.kill()
        worker.wait()
    result = run(command, tmp_path, env=zoo_env(**heartbeat), timeout=400)
    assert "fill the study to --max-total-trials 2" in result.stderr  # it waited for the zombie
    trials = optuna.load_study(study_name="anq-zombie", storage=postgres_url).trials
    states = [trial.state.name for trial in trials]
    assert states[0] == "FAIL" and "RUNNING" not in states, states
    finished = [trial for trial in trials if trial.state.name in ("COMPLETE", "PRUNED")]
    assert len(finished) == 2 and any(trial.system_attrs.get("failed_trial") == 0 for trial in finished), states


@pytest.mark.slow
def test_a_postgresql_restart_during_a_trial_is_waited_out(tmp_path, postgres_url):
    optuna.create_study(study_name="anq-restart", storage=postgres_url, direction="maximize")
    command = [sys.executable, "-m", *tuning_command("--n-trials", "1", "--storage", postgres_url,
                                                     "--study-name", "anq-restart")]
    worker = subprocess.Popen(command, cwd=tmp_path, env=zoo_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
    try:
        wait_for_a_running_trial(worker, "anq-restart", postgres_url)
        POSTGRES_RESTART[0](6.0)  # the server is gone for 6 s while the trial runs (and, mostly, while it ends)
        output, _ = worker.communicate(timeout=300)
    finally:
        if worker.poll() is None:
            worker.kill()
    assert worker.returncode == 0 and "UnboundLocalError" not in output, output[-4000:]
    assert [trial.state.name for trial in optuna.load_study(study_name="anq-restart", storage=postgres_url).trials] == ["COMPLETE"]

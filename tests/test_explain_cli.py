"""`python -m sb3_anq.explain`: what it says when the run, the file or the env is not what it needs
(one line, no traceback), and the defaults its --help shows."""

import pathlib
import re
import subprocess
import sys

import pytest

from sb3_anq import ANQ
from sb3_anq.explain.__main__ import main, parse_args

ENV_ID = "Pendulum-v1"


@pytest.fixture(scope="module")
def pendulum_model(tmp_path_factory) -> pathlib.Path:
    path = tmp_path_factory.mktemp("explain-cli") / "anq_pendulum.zip"
    ANQ("MlpPolicy", ENV_ID, buffer_size=1_000, batch_size=64, train_freq=100, gradient_steps=2, seed=0).learn(150).save(path)
    return path


def error_of(argv: list[str]) -> str:
    with pytest.raises(SystemExit) as raised:
        main(argv)
    message = str(raised.value.code)
    assert message.startswith("python -m sb3_anq.explain: error: ") and "\n" not in message, message
    return message


def test_help_shows_the_defaults(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--help"])
    options = capsys.readouterr().out.split("options:", 1)[1]
    entries = {}  # option -> its help text, one line (argparse wraps them)
    for entry in re.split(r"\n  (?=-)", options):
        names = re.findall(r"--[a-z-]+", entry.split("  ", 1)[0])
        entries.update({name: " ".join(entry.split()) for name in names})
    for option, default in (("--top", 3), ("--n-samples", 6), ("--max-steps", 1000), ("--seed", 0), ("--folder", "logs")):
        assert entries[option].endswith(f"(default: {default})"), entries[option]
    assert "default: None" not in options and "default: False" not in options


def test_a_missing_run_folder_or_model(tmp_path):
    assert f"no run of anq on {ENV_ID} in {tmp_path / 'logs' / 'anq'}" in error_of(["--env", ENV_ID, "-f", str(tmp_path / "logs")])
    (tmp_path / "logs" / "anq" / f"{ENV_ID}_1").mkdir(parents=True)
    assert "best_model.zip" in error_of(["--env", ENV_ID, "-f", str(tmp_path / "logs"), "--load-best"])
    assert f"{ENV_ID}_7 folder was not found" in error_of(["--env", ENV_ID, "-f", str(tmp_path / "logs"), "--exp-id", "7"])
    assert "no ANQ model at" in error_of(["--model", str(tmp_path / "missing.zip"), "--env", ENV_ID])
    (tmp_path / "junk.zip").write_bytes(b"not a model")
    assert "junk.zip is not an ANQ model file" in error_of(["--model", str(tmp_path / "junk.zip"), "--env", ENV_ID])


def test_an_env_that_does_not_fit_the_model(pendulum_model):
    message = error_of(["--model", str(pendulum_model), "--env", "InvertedPendulum-v4", "--no-render"])
    assert "was trained on an env with observation space Box" in message and "pass the --env it was trained on" in message
    assert "cannot make the env 'NoSuchEnv-v0'" in error_of(["--model", str(pendulum_model), "--env", "NoSuchEnv-v0"])


def test_the_command_prints_one_line_and_no_traceback(tmp_path):
    result = subprocess.run([sys.executable, "-m", "sb3_anq.explain", "--env", ENV_ID, "-f", str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [f"python -m sb3_anq.explain: error: no run of anq on {ENV_ID} in "
                                                  f"{tmp_path / 'anq'}: expected {tmp_path / 'anq'}/{ENV_ID}_N, as "
                                                  f"`python -m rl_zoo3.train --algo anq --env {ENV_ID}` writes (or pass -f, --model)."]

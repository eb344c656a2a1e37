"""
RL Zoo and Optuna support: ``python -m rl_zoo3.train --algo anq ...`` after a plain install.

- ``_hook.py``: the start-up import hook (standard library only) that the install places in
  site-packages with a ``.pth`` line; it registers ANQ when the zoo's modules load.
- ``registration.py``: what is registered (``ALGOS``, the Optuna sampler and converter, the
  default ``hyperparams/anq.yml``).
- ``hyperparams_opt.py``: the ANQ search space for ``-optimize``.
- ``tuning.py``: distributed tuning with a heartbeat, so that a killed worker's trial is retried.
- ``resume.py``: ``-i model.zip`` resumes from that file's memory, never a stale ``replay_buffer.pkl``.
- ``verdict.py``: the evaluation and the one line a training run ends with.
- ``wrappers.py``: faster offscreen MuJoCo rendering for ``rl_zoo3.record_video``.

This module imports neither torch nor the zoo.
"""

from __future__ import annotations

import pathlib

#: The name of ANQ on the zoo's command line (``--algo anq``).
ALGO_NAME = "anq"


#: Named hyperparameter files: ``-conf paper`` on the zoo's command line reads ``anq_paper.yml``.
PRESETS = {"default": "anq.yml", "paper": "anq_paper.yml"}


def hyperparams_path(preset: str = "default") -> pathlib.Path:
    """
    A hyperparameter file of ANQ in the zoo's format: ``"default"`` (``anq.yml``, what the zoo reads
    without ``-conf``: the settings tuned in this project) or ``"paper"`` (``anq_paper.yml``: the
    paper's settings on every task). The copy shipped inside the installed package, else (editable
    install, source checkout) the project's ``hyperparams/`` folder.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown ANQ hyperparameter preset {preset!r}: choose one of {sorted(PRESETS)}.")
    name = PRESETS[preset]
    here = pathlib.Path(__file__).resolve().parent
    for candidate in (here / "hyperparams" / name, here.parents[1] / "hyperparams" / name):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        f"sb3-anq's RL Zoo hyperparameters ({name}) are missing: looked in {here / 'hyperparams'} and "
        f"{here.parents[1] / 'hyperparams'}. Reinstall sb3-anq, or pass -conf path/to/{name}."
    )


def register() -> None:
    """
    Register ANQ with the zoo in this process by hand (the start-up hook does it without this call,
    e.g. when the install did not run its ``.pth`` line, or under ``python -S``).
    """
    from sb3_anq.zoo import _hook

    _hook.install()
    import rl_zoo3.exp_manager  # noqa: F401 - loading it registers ANQ through the hook
    import rl_zoo3.hyperparams_opt  # noqa: F401
    import rl_zoo3.utils  # noqa: F401


__all__ = ["ALGO_NAME", "PRESETS", "hyperparams_path", "register"]

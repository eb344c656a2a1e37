"""What ANQ adds to each RL Zoo module when it loads (called by the start-up hook, see ``_hook.py``)."""

from __future__ import annotations

import functools
import inspect
import os
from types import ModuleType
from typing import Any

from sb3_anq.zoo import ALGO_NAME, PRESETS, hyperparams_path


def on_zoo_module(module: ModuleType) -> None:
    """Register ANQ in ``module`` if it is one of the zoo modules that need it; idempotent."""
    name = module.__name__
    if name == "rl_zoo3.utils":
        from sb3_anq import ANQ

        module.ALGOS.setdefault(ALGO_NAME, ANQ)
    elif name == "rl_zoo3.hyperparams_opt":
        from sb3_anq.zoo.hyperparams_opt import convert_anq_params, sample_anq_params

        module.HYPERPARAMS_SAMPLER.setdefault(ALGO_NAME, sample_anq_params)
        converters = getattr(module, "HYPERPARAMS_CONVERTER", None)  # rl-zoo3 >= 2.4 has one
        if converters is not None:
            converters.setdefault(ALGO_NAME, convert_anq_params)
    elif name == "rl_zoo3.exp_manager":
        _patch_experiment_manager(module.ExperimentManager)
        _patch_runs(module.ExperimentManager)


def _patch_experiment_manager(manager: type) -> None:
    """
    Additions to ``ExperimentManager`` that read ANQ's settings, each only for ``--algo anq``:

    - without ``-conf``, read this project's ``hyperparams/anq.yml`` (the zoo only looks inside its
      own package); ``-conf paper`` (a preset name, see ``sb3_anq.zoo.PRESETS``) reads ``anq_paper.yml``;
    - give each Optuna trial the run's budget as the user attribute ``n_timesteps``, so that the
      sampler keeps ``train_freq`` small enough for several learning phases to happen;
    - read the entries' ``noise_std`` (and ``noise_std_final``) without ``noise_type`` as ANQ's own
      Gaussian noise (:func:`zoo_action_noise`); with ``noise_type`` the zoo builds its own noise;
    - run torch and FAISS on ``--num-threads`` threads, one where it is not given (:func:`set_threads`).
    """
    if getattr(manager, "_sb3_anq_patched", False):
        return
    original_init = manager.__init__
    original_objective = manager.objective
    original_noise = manager._preprocess_action_noise
    init_signature = inspect.signature(original_init)

    @functools.wraps(original_init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        if self.algo == ALGO_NAME:
            bound = init_signature.bind(self, *args, **kwargs)
            config = bound.arguments.get("config")
            if config is None:
                self.config = str(hyperparams_path())
            elif config in PRESETS and not os.path.exists(config):  # -conf paper: a preset by name
                self.config = str(hyperparams_path(config))
            set_threads(getattr(self.args, "num_threads", -1))

    @functools.wraps(original_objective)
    def objective(self: Any, trial: Any) -> float:
        if self.algo == ALGO_NAME:
            trial.set_user_attr("n_timesteps", int(self.n_timesteps))
        return original_objective(self, trial)

    @functools.wraps(original_noise)
    def _preprocess_action_noise(self: Any, hyperparams: dict[str, Any], saved_hyperparams: dict[str, Any], env: Any) -> dict[str, Any]:
        if self.algo == ALGO_NAME:
            hyperparams = zoo_action_noise(hyperparams, int(env.action_space.shape[0]))
        return original_noise(self, hyperparams, saved_hyperparams, env)

    manager.__init__ = __init__
    manager.objective = objective
    manager._preprocess_action_noise = _preprocess_action_noise
    manager._sb3_anq_patched = True


def set_threads(num_threads: int) -> None:
    """Torch's and FAISS's threads for an ANQ run of the zoo: ``--num-threads`` where given, else one.

    The libraries' defaults, one thread per core in each of torch's and FAISS's OpenMP pools, make a
    run whose cores are shared wait at every parallel region for threads that wait for a core: beside
    two busy processes on 2 cores a small task took 10.1x its time alone at the defaults and 1.65x at
    one thread, and alone at most a fifth longer at one (``benchmarks/threads.py``,
    ``results/threads_default_one_thread.txt``).
    ``--num-threads N`` (or ``OMP_NUM_THREADS``, which the zoo leaves to torch) gives both N threads: on
    a machine of one's own they halve a learning phase of a large memory (docs/results.md, "Speed").
    """
    import faiss
    import torch

    if num_threads > 0:
        torch.set_num_threads(num_threads)
    elif "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)
    faiss.omp_set_num_threads(torch.get_num_threads())


def zoo_action_noise(hyperparams: dict[str, Any], action_dim: int) -> dict[str, Any]:
    """
    A zoo entry's noise keys as ANQ's ``action_noise``. Without ``noise_type``: ``noise_std`` is sigma
    of ANQ's Gaussian noise in scaled action units (default 0.1) and ``noise_std_final`` (if not None)
    the sigma it decays to over the budget, drawn from ANQ's own noise stream. With ``noise_type``
    the zoo builds its noise from ``noise_std`` itself; ``noise_std_final`` cannot schedule it.
    """
    from sb3_anq.common.noise import DEFAULT_SIGMA, gaussian_noise

    hyperparams = dict(hyperparams)
    final = hyperparams.pop("noise_std_final", None)
    if hyperparams.get("noise_type") is not None:
        if final is not None:
            raise ValueError("noise_std_final decays ANQ's own Gaussian noise; it cannot schedule the zoo's noise_type "
                             f"{hyperparams['noise_type']!r} noise. Drop one of them (e.g. -params noise_std_final:None).")
        return hyperparams
    if "noise_std" in hyperparams or final is not None:
        hyperparams["action_noise"] = gaussian_noise(action_dim, float(hyperparams.pop("noise_std", DEFAULT_SIGMA)), final)
    return hyperparams


def _patch_runs(manager: type) -> None:
    """
    What the zoo does around a run of ANQ, each only for ``--algo anq``:

    - ``-optimize`` with ``--storage``: a storage with a heartbeat, so that the trial of a killed
      worker is failed and tried again (``sb3_anq.zoo.tuning``);
    - ``-i model.zip``: the memory of that file, never a ``replay_buffer.pkl`` of another point of
      the run; ``--save-replay-buffer`` writes the pickle atomically (``sb3_anq.zoo.resume``);
    - the end of training: an evaluation and a one-line verdict (``sb3_anq.zoo.verdict``);
    - ``--trial-id 0`` loads trial 0's parameters (the zoo skips them: ``if ... and self.trial_id:``).
    """
    if getattr(manager, "_sb3_anq_runs_patched", False):
        return
    original_optimization = manager.hyperparameters_optimization
    original_load = manager._load_pretrained_agent
    original_save = manager.save_trained_model
    original_learn = manager.learn
    original_read = manager.read_hyperparameters

    @functools.wraps(original_optimization)
    def hyperparameters_optimization(self: Any) -> None:
        if self.algo != ALGO_NAME or self.storage is None:
            return original_optimization(self)
        from sb3_anq.zoo.tuning import optimize_with_heartbeat

        return optimize_with_heartbeat(self, original_optimization)

    @functools.wraps(original_load)
    def _load_pretrained_agent(self: Any, hyperparams: dict[str, Any], env: Any) -> Any:
        if self.algo != ALGO_NAME:
            return original_load(self, hyperparams, env)
        from sb3_anq.zoo.resume import load_pretrained_agent

        return load_pretrained_agent(self, hyperparams, env)

    @functools.wraps(original_save)
    def save_trained_model(self: Any, model: Any) -> None:
        if self.algo != ALGO_NAME or not self.save_replay_buffer:
            return original_save(self, model)
        from sb3_anq.zoo.resume import save_replay_buffer

        self.save_replay_buffer = False  # the zoo's own write is not atomic
        try:
            original_save(self, model)
        finally:
            self.save_replay_buffer = True
        print("Saving replay buffer")
        save_replay_buffer(model, self.save_path)

    @functools.wraps(original_learn)
    def learn(self: Any, model: Any) -> None:
        if self.algo != ALGO_NAME:
            return original_learn(self, model)
        from sb3_anq.zoo.verdict import learn_with_verdict

        return learn_with_verdict(self, model, original_learn)

    @functools.wraps(original_read)
    def read_hyperparameters(self: Any) -> Any:
        if self.algo != ALGO_NAME or self.trial_id != 0 or not (self.storage and self.study_name):
            return original_read(self)
        # Trial 0's parameters where the zoo would put a trial's: over the yml, under -params.
        print("Loading from Optuna study... (trial 0)")
        custom = self.custom_hyperparams
        self.custom_hyperparams = {**self.load_trial(self.storage, self.study_name, 0), **(custom or {})}
        try:
            return original_read(self)
        finally:
            self.custom_hyperparams = custom

    manager.hyperparameters_optimization = hyperparameters_optimization
    manager.read_hyperparameters = read_hyperparameters
    manager._load_pretrained_agent = _load_pretrained_agent
    manager.save_trained_model = save_trained_model
    manager.learn = learn
    manager._sb3_anq_runs_patched = True

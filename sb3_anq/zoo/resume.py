"""
Continuing a zoo run (``-i path/to/model.zip``) from the memory in that file.

The zoo loads the agent, then any ``replay_buffer.pkl`` in the same folder. For SAC that pickle is
the only copy of the replay buffer; for ANQ the memory is the policy and every saved zip carries it,
while the zoo writes the pickle only at the end of a run (``--save-replay-buffer``): resuming from
``rl_model_4000_steps.zip`` would replace that checkpoint's 3,999 rows by the run's final memory.
So for ANQ the pickle is never loaded: it is checked against the zip's memory and, when it differs
or cannot be read, a warning says so and why. The pickle is also written atomically (a temporary
file, then a rename), so a kill during that write leaves the previous file or none.
"""

from __future__ import annotations

import os
import pickle
import warnings
from typing import Any

import numpy as np

#: The file the zoo writes with ``--save-replay-buffer`` and reads back with ``-i``.
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
#: Memory fields compared to tell whether a pickle holds the same memory as a model.
COMPARED_FIELDS = ("observation", "action", "reward")


def load_pretrained_agent(manager: Any, hyperparams: dict[str, Any], env: Any) -> Any:
    """The zoo's ``_load_pretrained_agent`` for ANQ: the model with its own memory; the pickle only checked."""
    from rl_zoo3.utils import ALGOS

    print("Loading pretrained agent")
    del hyperparams["policy"]  # as the zoo does: the saved policy is kept
    hyperparams.pop("policy_kwargs", None)
    model = ALGOS[manager.algo].load(manager.trained_agent, env=env, seed=manager.seed,
                                     tensorboard_log=manager.tensorboard_log, verbose=manager.verbose,
                                     device=manager.device, **hyperparams)
    pickle_path = os.path.join(os.path.dirname(manager.trained_agent), REPLAY_BUFFER_FILE)
    if os.path.exists(pickle_path):
        check_replay_buffer(pickle_path, model, manager.trained_agent)
    return model


def check_replay_buffer(pickle_path: str, model: Any, model_path: str) -> bool:
    """
    Compare the memory pickled at ``pickle_path`` with ``model``'s (loaded from ``model_path``): True
    when they are the same rows; otherwise warn why the pickle is ignored and return False. The
    model keeps its own memory either way.
    """
    memory = model.memory
    kept = f"resuming from the memory in {model_path} ({len(memory)} rows)"
    try:
        with open(pickle_path, "rb") as file:
            pickled = pickle.load(file)
    except Exception as error:  # noqa: BLE001 - a truncated pickle raises anything from EOFError to KeyError
        reason = str(error) or "the file is empty or truncated"
        warnings.warn(f"ignored {pickle_path}: it cannot be read ({type(error).__name__}: {reason}; was the run "
                      f"killed while the zoo wrote it?); {kept}.", stacklevel=2)
        return False
    if not hasattr(pickled, "live_keys"):
        warnings.warn(f"ignored {pickle_path}: it holds a {type(pickled).__name__}, not an ANQ memory; {kept}.",
                      stacklevel=2)
        return False
    keys, pickled_keys = memory.live_keys(), pickled.live_keys()
    if not np.array_equal(keys, pickled_keys):
        span = f"keys {pickled_keys.min()}-{pickled_keys.max()}" if len(pickled_keys) else "no rows"
        own = f"keys {keys.min()}-{keys.max()}" if len(keys) else "no rows"
        warnings.warn(
            f"ignored {pickle_path}: it holds {len(pickled_keys)} rows ({span}) where {model_path} holds "
            f"{len(keys)} ({own}): the pickle is the memory of another point of the run (the zoo writes it at "
            f"the end of a run, a checkpoint is saved earlier); {kept}.", stacklevel=2)
        return False
    ours, theirs = memory.get(keys, COMPARED_FIELDS), pickled.get(keys, COMPARED_FIELDS)
    differing = [name for name in COMPARED_FIELDS if not np.array_equal(ours[name], theirs[name])]
    if differing:
        warnings.warn(f"ignored {pickle_path}: its rows have the same keys as {model_path}'s but other "
                      f"{', '.join(differing)} values (the memory of another run); {kept}.", stacklevel=2)
        return False
    print(f"{pickle_path} holds the same {len(keys)} rows as {model_path}: the memory is the zip's")
    return True


def save_replay_buffer(model: Any, save_path: str) -> str:
    """``--save-replay-buffer``: the memory pickled as the zoo does, but atomically (temporary file, rename)."""
    path = os.path.join(save_path, REPLAY_BUFFER_FILE)
    temporary = os.path.join(save_path, f".replay_buffer.tmp-{os.getpid()}.pkl")  # SB3 adds .pkl if missing
    try:
        model.save_replay_buffer(temporary)
        descriptor = os.open(temporary, os.O_RDONLY)
        try:
            os.fsync(descriptor)
        finally:
            os.close(descriptor)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise
    return path

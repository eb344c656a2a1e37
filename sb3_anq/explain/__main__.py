"""Write an HTML report of why a trained ANQ agent acts as it does, over one episode.

    python -m sb3_anq.explain --algo anq --env Hopper-v4 -f logs/          # the zoo's layout, latest run
    python -m sb3_anq.explain --algo anq --env Hopper-v4 -f logs/ --exp-id 2 --load-best
    python -m sb3_anq.explain --model anq_hopper.zip --env Hopper-v4 -o why.html
    python -m sb3_anq.explain --model anq_hopper.zip --env Hopper-v4 --interactive -o why.html   # the viewer

An agent is found the way rl_zoo3's enjoy finds one: ``{folder}/{algo}/{env}_{exp_id}/{env}.zip``
(``best_model.zip`` with ``--load-best``, ``rl_model_{N}_steps.zip`` with ``--load-checkpoint N``),
exp id 0 meaning the latest run; the run's ``{env}/config.yml``, ``args.yml`` and
``vecnormalize.pkl`` give the env wrapper, the env kwargs and the VecNormalize statistics.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
from typing import Any

from sb3_anq.common.rendering import use_offscreen_gl

use_offscreen_gl()  # before anything imports a renderer

#: Algorithms this report can explain (their policy is a memory).
ALGOS = ("anq",)


class UsageError(Exception):
    """A problem with what was asked (a missing run, file or a mismatched env): one line, no traceback."""


def find_zoo_model(args: argparse.Namespace) -> tuple[str, str]:
    """``(model_path, log_path)`` of a zoo run, found by rl_zoo3's own ``get_model_path`` (as its enjoy does)."""
    try:
        from huggingface_sb3 import EnvironmentName
        from rl_zoo3.utils import get_latest_run_id, get_model_path
    except ImportError:
        raise UsageError("finding a run in the zoo's log folder needs rl_zoo3 (pip install 'sb3-anq[zoo]'); "
                         "or pass the model file with --model.") from None
    env_name = EnvironmentName(args.env)
    algo_folder = os.path.join(args.folder, args.algo)
    if args.exp_id == 0 and get_latest_run_id(algo_folder, env_name) == 0:
        raise UsageError(f"no run of {args.algo} on {args.env} in {algo_folder}: expected {algo_folder}/{env_name}_N, "
                         f"as `python -m rl_zoo3.train --algo {args.algo} --env {args.env}` writes (or pass -f, --model).")
    try:
        _, model_path, log_path = get_model_path(args.exp_id, args.folder, args.algo, env_name, args.load_best,
                                                 args.load_checkpoint, args.load_last_checkpoint)
    except (AssertionError, ValueError) as error:  # the zoo's messages name the folder or file
        raise UsageError(str(error)) from None
    return model_path, log_path


def check_env_fits(model: Any, env_id: str, env_kwargs: dict[str, Any], model_path: str) -> None:
    """The env must have the spaces the model was trained on; say which differ and what to do."""
    import gymnasium as gym

    try:
        env = gym.make(env_id, **env_kwargs)
    except gym.error.Error as error:
        raise UsageError(f"cannot make the env {env_id!r}: {error}") from None
    try:
        for name in ("observation_space", "action_space"):
            theirs, ours = getattr(env, name), getattr(model, name)
            if theirs.shape != ours.shape or type(theirs) is not type(ours):
                raise UsageError(f"{model_path} was trained on an env with {name.replace('_', ' ')} {ours}, but {env_id} "
                                 f"has {theirs}: pass the --env it was trained on.")
    finally:
        env.close()


def saved_env_settings(stats_path: str) -> tuple[dict[str, Any], dict[str, Any], str | None]:
    """``(hyperparams, env_kwargs, vecnormalize_path)`` saved by the zoo beside a run (empty if none)."""
    hyperparams: dict[str, Any] = {}
    env_kwargs: dict[str, Any] = {}
    config, args_file = os.path.join(stats_path, "config.yml"), os.path.join(stats_path, "args.yml")
    if os.path.isfile(config) or os.path.isfile(args_file):
        try:
            import yaml
        except ImportError:
            raise UsageError(f"{stats_path} holds the zoo's config.yml/args.yml: reading them needs pyyaml (pip install 'sb3-anq[zoo]').") from None
        if os.path.isfile(config):
            with open(config) as file:
                hyperparams = yaml.load(file, Loader=yaml.UnsafeLoader) or {}
            if isinstance(hyperparams, list):  # older zoo versions save an ordered list of pairs
                hyperparams = dict(hyperparams)
            env_kwargs.update(hyperparams.pop("env_kwargs", None) or {})
        if os.path.isfile(args_file):
            with open(args_file) as file:
                loaded = yaml.load(file, Loader=yaml.UnsafeLoader) or {}
            if isinstance(loaded, list):
                loaded = dict(loaded)
            if loaded.get("env_kwargs") is not None:
                env_kwargs = dict(loaded["env_kwargs"])
    normalize_path = os.path.join(stats_path, "vecnormalize.pkl")
    wants_normalize = bool(hyperparams.get("normalize", False)) if hyperparams else os.path.isfile(normalize_path)
    if wants_normalize and not os.path.isfile(normalize_path):
        raise UsageError(f"the run was trained with VecNormalize but {normalize_path} is missing.")
    return hyperparams, env_kwargs, normalize_path if wants_normalize else None


def parse_env_kwargs(pairs: list[str]) -> dict[str, Any]:
    """``["name:value", ...]`` (rl_zoo3's ``--env-kwargs`` form) as a dict, values as Python literals."""
    import ast

    kwargs: dict[str, Any] = {}
    for pair in pairs:
        name, sep, value = pair.partition(":")
        if not sep or not name:
            raise UsageError(f"--env-kwargs takes NAME:VALUE pairs, got {pair!r}.")
        try:
            kwargs[name] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            kwargs[name] = value  # a plain string
    return kwargs


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The module docstring as written, and each option's default where it has one worth showing."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = not (action.default is None or action.default is False or action.default == [] or action.default == argparse.SUPPRESS)
        if "%(default)" not in text and shown and action.option_strings:
            text += " (default: %(default)s)"
        return text


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m sb3_anq.explain", description=__doc__, formatter_class=_HelpFormatter)
    parser.add_argument("--env", required=True, help="environment id, e.g. Hopper-v4")
    parser.add_argument("--algo", default="anq", choices=ALGOS, help="the zoo's --algo of the run")
    parser.add_argument("-f", "--folder", default="logs", help="the zoo's log folder")
    parser.add_argument("--exp-id", type=int, default=0, help="run N of {env}_N (0: the latest)")
    parser.add_argument("--load-best", action="store_true", help="load best_model.zip")
    parser.add_argument("--load-checkpoint", type=str, default=None, help="load rl_model_{N}_steps.zip")
    parser.add_argument("--load-last-checkpoint", action="store_true", help="load the run's latest rl_model_*_steps.zip")
    parser.add_argument("--model", default=None, help="a model file instead of the zoo folder")
    parser.add_argument("--vecnormalize", default=None, help="VecNormalize statistics (.pkl) for --model")
    parser.add_argument("-o", "--output", default=None, help="the HTML file (default: explain_{env}.html beside the model)")
    parser.add_argument("--json", default=None, help="also write every step's explanation as JSON here")
    parser.add_argument("--env-kwargs", nargs="+", default=[], metavar="NAME:VALUE",
                        help="env keyword arguments (Python literals), e.g. terminate_when_unhealthy:False")
    parser.add_argument("--interactive", action="store_true",
                        help="write the interactive viewer (every step, neighbours' episodes, what-if-forgotten) instead of the static report")
    parser.add_argument("--n-samples", type=int, default=6, help="static report: steps of the episode shown in detail")
    parser.add_argument("--top", type=int, default=3, help="retrieved states shown per step")
    parser.add_argument("--max-steps", type=int, default=1000, help="steps of the episode at most")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episode's env reset")
    parser.add_argument("--width", type=int, default=None, help="frame width in px (default: 240 static, 128 interactive)")
    parser.add_argument("--height", type=int, default=None, help="frame height in px (default: as --width)")
    parser.add_argument("--context", type=int, default=10, help="interactive: rows of a neighbour's episode shown each side of it")
    parser.add_argument("--forget-rows", type=int, default=1,
                        help="interactive: rows per step whose forgetting is precomputed (the chosen one first; 0: none)")
    parser.add_argument("--forget-steps", type=int, default=None,
                        help="interactive: precompute it at this many evenly spaced steps (default: every step, "
                             "or as many evenly spaced steps as fit in about a minute of forget calls)")
    parser.add_argument("--no-render", action="store_true", help="show observation vectors instead of frames")
    parser.add_argument("--device", default="cpu", help="torch device of the Sim-Encoder")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> pathlib.Path:
    args = parse_args(argv)
    try:
        return explain(args)
    except UsageError as error:
        raise SystemExit(f"python -m sb3_anq.explain: error: {error}") from None


def explain(args: argparse.Namespace) -> pathlib.Path:
    """Write the report or the viewer that ``args`` ask for."""
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)  # gymnasium's "-v4 is out of date"

    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from sb3_anq import ANQ
    from sb3_anq.explain.report import write_report
    from sb3_anq.explain.viewer import write_viewer

    hyperparams: dict[str, Any] = {}
    env_kwargs: dict[str, Any] = {}
    if args.model is not None:
        model_path = args.model
        normalize_path = args.vecnormalize
        if normalize_path is None:  # the zoo's layout beside the model, or the file next to it
            for candidate in (os.path.join(os.path.dirname(model_path), args.env, "vecnormalize.pkl"),
                              os.path.join(os.path.dirname(model_path), "vecnormalize.pkl")):
                if os.path.isfile(candidate):
                    normalize_path = candidate
                    break
    else:
        model_path, log_path = find_zoo_model(args)
        hyperparams, env_kwargs, normalize_path = saved_env_settings(os.path.join(log_path, args.env))
        if args.vecnormalize is not None:
            normalize_path = args.vecnormalize
    env_kwargs.update(parse_env_kwargs(args.env_kwargs))

    env_wrapper = None
    if hyperparams.get("env_wrapper"):
        try:
            from rl_zoo3.utils import get_wrapper_class
        except ImportError:
            raise UsageError("the run's config.yml names an env_wrapper: applying it needs rl_zoo3 (pip install 'sb3-anq[zoo]').") from None
        env_wrapper = get_wrapper_class(hyperparams)

    print(f"Loading {model_path}", file=sys.stderr)
    try:
        model = ANQ.load(model_path, device=args.device)
    except (OSError, ValueError) as error:  # a missing, damaged or foreign file: ANQ.load names it
        raise UsageError(str(error)) from None
    check_env_fits(model, args.env, env_kwargs, model_path)
    vec_normalize = None
    if normalize_path is not None:
        print(f"Loading VecNormalize statistics {normalize_path}", file=sys.stderr)
        vec_normalize = VecNormalize.load(normalize_path, DummyVecEnv([lambda: gym.make(args.env, **env_kwargs)]))
        vec_normalize.training = False
        vec_normalize.norm_reward = False

    output = args.output or os.path.join(os.path.dirname(os.path.abspath(model_path)), f"explain_{args.env}.html")
    width = args.width or (128 if args.interactive else 240)
    common = dict(vec_normalize=vec_normalize, top=args.top, max_steps=args.max_steps, seed=args.seed, width=width,
                  height=args.height or width, render=not args.no_render, env_kwargs=env_kwargs, env_wrapper=env_wrapper,
                  json_path=args.json)
    if args.interactive:
        viewer = write_viewer(model, args.env, output, context=args.context, forget_rows=args.forget_rows,
                              forget_steps=args.forget_steps, **common)
        rendered = f", {viewer.n_frames} frames at {viewer.render_ms_per_frame:.0f} ms each" if viewer.n_frames else ""
        print(
            f"Wrote {viewer.path} ({viewer.size_bytes / 1e6:.1f} MB): episode of {viewer.episode_length} steps, "
            f"return {viewer.episode_return:.2f}, {viewer.n_rows} rows shown of {viewer.memory_rows} in memory{rendered}; what if forgotten: "
            f"{viewer.forget_rows} row(s) per step at {viewer.forget_steps} steps, {viewer.n_reindexes} forget calls "
            f"in {viewer.forget_seconds:.1f} s; {viewer.seconds:.1f} s in all"
        )
        return viewer.path
    summary = write_report(model, args.env, output, n_samples=args.n_samples, **common)
    rendered = f", {summary.n_frames} frames at {summary.render_ms_per_frame:.0f} ms each" if summary.n_frames else ""
    print(
        f"Wrote {summary.path}: episode of {summary.episode_length} steps, return {summary.episode_return:.2f}, "
        f"steps shown {list(summary.sampled_steps)}{rendered}, {summary.seconds:.1f} s"
    )
    return summary.path


if __name__ == "__main__":
    main()

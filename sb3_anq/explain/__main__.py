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

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports a renderer: offscreen, no display

import argparse  # noqa: E402
import glob  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
from typing import Any  # noqa: E402

#: Algorithms this report can explain (their policy is a memory).
ALGOS = ("anq",)


def get_latest_run_id(log_path: str, env_name: str) -> int:
    """The largest N of the ``{env_name}_N`` folders in ``log_path`` (0 if none): rl_zoo3's rule."""
    max_run_id = 0
    for path in glob.glob(os.path.join(log_path, env_name + "_[0-9]*")):
        run_id = path.split("_")[-1]
        path_without_run_id = path[: -len(run_id) - 1]
        if path_without_run_id.endswith(env_name) and run_id.isdigit() and int(run_id) > max_run_id:
            max_run_id = int(run_id)
    return max_run_id


def get_model_path(
    exp_id: int,
    folder: str,
    algo: str,
    env_name: str,
    load_best: bool = False,
    load_checkpoint: str | None = None,
    load_last_checkpoint: bool = False,
) -> tuple[str, str]:
    """``(model_path, log_path)`` of a zoo run, as rl_zoo3's enjoy finds them; clear errors otherwise."""
    if exp_id == 0:
        exp_id = get_latest_run_id(os.path.join(folder, algo), env_name)
    log_path = os.path.join(folder, algo, f"{env_name}_{exp_id}") if exp_id > 0 else os.path.join(folder, algo)
    if not os.path.isdir(log_path):
        raise FileNotFoundError(f"no run folder {log_path} (expected {folder}/{algo}/{env_name}_N from the zoo's train).")
    if load_best:
        model_path = os.path.join(log_path, "best_model.zip")
    elif load_checkpoint is not None:
        model_path = os.path.join(log_path, f"rl_model_{load_checkpoint}_steps.zip")
    elif load_last_checkpoint:
        checkpoints = glob.glob(os.path.join(log_path, "rl_model_*_steps.zip"))
        if not checkpoints:
            raise FileNotFoundError(f"no checkpoint rl_model_*_steps.zip in {log_path}.")
        model_path = max(checkpoints, key=lambda path: int(path.split("_")[-2]))
    else:
        model_path = os.path.join(log_path, f"{env_name}.zip")
    if not os.path.isfile(model_path):
        raise FileNotFoundError(f"no model for {algo} on {env_name}: {model_path} does not exist.")
    return model_path, log_path


def saved_env_settings(stats_path: str) -> tuple[dict[str, Any], dict[str, Any], str | None]:
    """``(hyperparams, env_kwargs, vecnormalize_path)`` saved by the zoo beside a run (empty if none)."""
    hyperparams: dict[str, Any] = {}
    env_kwargs: dict[str, Any] = {}
    config, args_file = os.path.join(stats_path, "config.yml"), os.path.join(stats_path, "args.yml")
    if os.path.isfile(config) or os.path.isfile(args_file):
        try:
            import yaml
        except ImportError:
            raise SystemExit(f"{stats_path} holds the zoo's config.yml/args.yml: reading them needs pyyaml (pip install 'sb3-anq[zoo]').") from None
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
        raise FileNotFoundError(f"the run was trained with VecNormalize but {normalize_path} is missing.")
    return hyperparams, env_kwargs, normalize_path if wants_normalize else None


def parse_env_kwargs(pairs: list[str]) -> dict[str, Any]:
    """``["name:value", ...]`` (rl_zoo3's ``--env-kwargs`` form) as a dict, values as Python literals."""
    import ast

    kwargs: dict[str, Any] = {}
    for pair in pairs:
        name, sep, value = pair.partition(":")
        if not sep or not name:
            raise SystemExit(f"--env-kwargs takes NAME:VALUE pairs, got {pair!r}.")
        try:
            kwargs[name] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            kwargs[name] = value  # a plain string
    return kwargs


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m sb3_anq.explain", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, help="environment id, e.g. Hopper-v4")
    parser.add_argument("--algo", default="anq", choices=ALGOS)
    parser.add_argument("-f", "--folder", default="logs", help="the zoo's log folder")
    parser.add_argument("--exp-id", type=int, default=0, help="run N of {env}_N (0: the latest)")
    parser.add_argument("--load-best", action="store_true", help="load best_model.zip")
    parser.add_argument("--load-checkpoint", type=str, default=None, help="load rl_model_{N}_steps.zip")
    parser.add_argument("--load-last-checkpoint", action="store_true")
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
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=None, help="frame width in px (default: 240 static, 128 interactive)")
    parser.add_argument("--height", type=int, default=None, help="frame height in px (default: as --width)")
    parser.add_argument("--context", type=int, default=10, help="interactive: rows of a neighbour's episode shown each side of it")
    parser.add_argument("--forget-rows", type=int, default=1,
                        help="interactive: rows per step whose forgetting is precomputed (the chosen one first; 0: none)")
    parser.add_argument("--forget-steps", type=int, default=None,
                        help="interactive: precompute it at this many evenly spaced steps (default: every step, "
                             "or as many evenly spaced steps as fit in about a minute of forget calls)")
    parser.add_argument("--no-render", action="store_true", help="show observation vectors instead of frames")
    parser.add_argument("--device", default="cpu")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> pathlib.Path:
    args = parse_args(argv)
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
        model_path, log_path = get_model_path(
            args.exp_id, args.folder, args.algo, args.env, args.load_best, args.load_checkpoint, args.load_last_checkpoint
        )
        hyperparams, env_kwargs, normalize_path = saved_env_settings(os.path.join(log_path, args.env))
        if args.vecnormalize is not None:
            normalize_path = args.vecnormalize
    env_kwargs.update(parse_env_kwargs(args.env_kwargs))

    env_wrapper = None
    if hyperparams.get("env_wrapper"):
        try:
            from rl_zoo3.utils import get_wrapper_class
        except ImportError:
            raise SystemExit("the run's config.yml names an env_wrapper: applying it needs rl_zoo3 (pip install 'sb3-anq[zoo]').") from None
        env_wrapper = get_wrapper_class(hyperparams)

    print(f"Loading {model_path}", file=sys.stderr)
    model = ANQ.load(model_path, device=args.device)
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
            f"return {viewer.episode_return:.2f}, {viewer.n_rows} memory rows{rendered}; what if forgotten: "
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

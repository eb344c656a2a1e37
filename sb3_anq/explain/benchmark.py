"""What explanations cost: ``python -m sb3_anq.explain.benchmark`` (figures quoted in the README).

1. one ``explain`` call vs one ``predict(deterministic=True)`` call, single observation and batch;
2. the per-step collection cost of keeping the MuJoCo state (``store_sim_state``), DummyVecEnv and
   SubprocVecEnv;
3. offscreen render time per frame, MuJoCo's default quality vs the report's;
4. (``--only viewer``) the interactive viewer on a memory of ``--viewer-rows`` rows (random-action
   transitions, one learning phase), "what if forgotten" at every step of a ``--viewer-steps`` episode:
   the time of one copy and one forget, the whole page's time and size.
"""

from __future__ import annotations

import argparse
import time
import warnings

from sb3_anq.common.rendering import use_offscreen_gl

use_offscreen_gl()

import numpy as np  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.vec_env import SubprocVecEnv  # noqa: E402

from sb3_anq import ANQ  # noqa: E402
from sb3_anq.common.sim_state import SimStateReader  # noqa: E402

TINY = dict(buffer_size=50_000, batch_size=64, gradient_steps=5, policy_kwargs=dict(net_arch=[256, 256, 256]))


def _best_of(fn, repeats: int, rounds: int = 5) -> float:
    """Seconds per call: the best of ``rounds`` rounds of ``repeats`` calls (least disturbed by other load)."""
    best = float("inf")
    for _ in range(rounds):
        tic = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - tic) / repeats)
    return best


def explain_vs_predict(env_id: str, steps: int, repeats: int) -> None:
    model = ANQ("MlpPolicy", env_id, train_freq=steps, seed=0, **TINY)
    model.learn(steps)
    obs = model.get_env().reset()
    batch = np.repeat(obs, 256, axis=0) + np.random.default_rng(0).normal(scale=0.01, size=(256, obs.shape[1])).astype(np.float32)
    for name, x in (("1 observation", obs[0]), ("batch of 256", batch)):
        n = repeats if x.ndim == 1 else max(1, repeats // 50)
        predict = _best_of(lambda: model.predict(x, deterministic=True), n)
        explain = _best_of(lambda: model.explain(x), n)
        print(f"{env_id} memory {len(model.memory)} rows, {name}: predict {predict * 1e6:.0f} us, "
              f"explain {explain * 1e6:.0f} us, ratio {explain / predict:.2f}")


def capture_cost(env_id: str, steps: int) -> None:
    for vec_env_cls, n_envs in ((None, 1), (SubprocVecEnv, 2)):
        env = make_vec_env(env_id, n_envs=n_envs, seed=0, vec_env_cls=vec_env_cls)
        reader = SimStateReader(env, allow_round_trip=True)
        env.reset()
        read = _best_of(reader.read, 2000 if reader.mode == "direct" else 200)
        kind = type(env).__name__
        models = {}
        for store in (False, True):  # an env each
            model_env = make_vec_env(env_id, n_envs=n_envs, seed=0, vec_env_cls=vec_env_cls)
            models[store] = ANQ("MlpPolicy", model_env, train_freq=100 * steps, store_sim_state=store, seed=0, **TINY)
        per_step = {False: float("inf"), True: float("inf")}
        for model in models.values():
            model.learn(200)  # warm up
        for _ in range(3):  # alternate, keep the best: the machine's other load hits both alike
            for store, model in models.items():
                tic = time.perf_counter()
                model.learn(steps, reset_num_timesteps=False)
                per_step[store] = min(per_step[store], (time.perf_counter() - tic) / (steps // n_envs))
        extra = per_step[True] - per_step[False]
        print(f"{env_id} {kind} x{n_envs}: one state read {read * 1e6:.1f} us ({reader.mode}, {reader.dim} floats/env); "
              f"collection per vec step (random actions) {per_step[False] * 1e6:.0f} us without, {per_step[True] * 1e6:.0f} us "
              f"with ({extra * 1e6:+.0f} us, {100 * extra / per_step[False]:+.1f}%)")
        for model in models.values():
            model.get_env().close()
        env.close()


def render_cost(env_id: str, frames: int) -> None:
    import gymnasium as gym

    from sb3_anq.explain.render import make_render_env

    for label, fast in (("MuJoCo default", False), ("report", True)):
        env = make_render_env(env_id, 240, 240, fast=fast) if fast else gym.make(env_id, render_mode="rgb_array", width=240, height=240)
        env.reset(seed=0)
        env.render()
        per_frame = _best_of(env.render, frames, rounds=3)
        print(f"{env_id} 240x240 render, {label} quality: {per_frame * 1e3:.1f} ms/frame")
        env.close()


def viewer_cost(env_id: str, n_rows: int, max_steps: int, forget_rows: int, output: str, seed: int = 0) -> None:
    import pathlib

    import gymnasium as gym

    from sb3_anq.explain.viewer import forgetting_copy, write_viewer

    tic = time.perf_counter()
    from stable_baselines3.common.logger import Logger

    model = ANQ("MlpPolicy", env_id, buffer_size=n_rows, train_freq=10**9, gradient_steps=50, seed=seed)
    model.set_logger(Logger(folder=None, output_formats=[]))  # train() outside learn(): nothing to log to
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    mujoco = hasattr(env.unwrapped, "data")
    for _ in range(n_rows):  # straight into the memory: no policy to run before the first phase
        sim_state = np.concatenate([env.unwrapped.data.qpos, env.unwrapped.data.qvel])[None] if mujoco else None
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        model.memory.append(obs[None], next_obs[None], model.policy.scale_action(action)[None], [reward], [terminated], [truncated],
                            sim_states=sim_state)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    model.train(gradient_steps=model.gradient_steps, batch_size=model.batch_size)
    print(f"{env_id}: memory of {len(model.memory)} rows filled and indexed in {time.perf_counter() - tic:.1f} s")
    tic = time.perf_counter()
    shadow = forgetting_copy(model.policy)
    copied = time.perf_counter() - tic
    tic = time.perf_counter()
    shadow.forget(shadow.memory.live_keys()[:1])
    forgot = time.perf_counter() - tic
    print(f"one copy of the policy {copied:.2f} s, one forget {forgot * 1e3:.1f} ms (the viewer makes both per row covered)")
    summary = write_viewer(model, env_id, output, max_steps=max_steps, forget_rows=forget_rows, forget_budget_s=float("inf"),
                           env_kwargs={"terminate_when_unhealthy": False} if env_id.startswith(("Hopper", "Walker2d", "Ant")) else None)
    print(f"viewer: {summary.episode_length} steps, what if forgotten at {summary.forget_steps} ({summary.n_reindexes} forget calls "
          f"in {summary.forget_seconds:.1f} s), {summary.n_rows} rows shown of {summary.memory_rows}, "
          f"{summary.size_bytes / 1e6:.1f} MB, {summary.seconds:.1f} s in all: {pathlib.Path(output).resolve()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v4")
    parser.add_argument("--steps", type=int, default=5_000, help="env steps collected for the memory / the capture timing")
    parser.add_argument("--repeats", type=int, default=500)
    parser.add_argument("--only", choices=("explain", "capture", "render", "viewer"), default=None)
    parser.add_argument("--viewer-rows", type=int, default=250_000, help="memory rows for the viewer's timing")
    parser.add_argument("--viewer-steps", type=int, default=1_000, help="episode steps of the viewer's timing")
    parser.add_argument("--viewer-forget-rows", type=int, default=1)
    parser.add_argument("--viewer-output", default="viewer_benchmark.html")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    if args.only in (None, "explain"):
        explain_vs_predict(args.env, args.steps, args.repeats)
    if args.only in (None, "capture"):
        capture_cost(args.env, args.steps)
    if args.only in (None, "render"):
        render_cost(args.env, 20)
    if args.only == "viewer":  # minutes at 250k rows: asked for by name only
        viewer_cost(args.env, args.viewer_rows, args.viewer_steps, args.viewer_forget_rows, args.viewer_output)


if __name__ == "__main__":
    main()

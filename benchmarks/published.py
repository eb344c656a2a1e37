"""Published RL Zoo results, used as a reference column by ``benchmarks.compare``.

Source: the ``benchmark.md`` table of the rl-baselines3-zoo repository, as copied in the project's
reference notes (``shared/reference/baselines.md``): one run each, deterministic evaluation, MuJoCo
**v3** envs (v4 is the same robot on the newer bindings, not an identical task), 1M env steps unless
the budget says otherwise. These numbers were not measured here.
"""

from __future__ import annotations

# (env family, algo) -> (mean return, budget in env steps)
PUBLISHED: dict[tuple[str, str], tuple[float, int]] = {
    ("Hopper", "a2c"): (733, 1_000_000),
    ("Hopper", "ppo"): (2410, 1_000_000),
    ("Hopper", "trpo"): (3618, 1_000_000),
    ("Hopper", "sac"): (2326, 1_000_000),
    ("Hopper", "td3"): (3606, 1_000_000),
    ("Hopper", "tqc"): (3754, 1_000_000),
    ("Walker2d", "ppo"): (3479, 1_000_000),
    ("Walker2d", "trpo"): (4933, 1_000_000),
    ("Walker2d", "sac"): (3863, 1_000_000),
    ("Walker2d", "td3"): (4718, 1_000_000),
    ("Walker2d", "tqc"): (4381, 1_000_000),
    ("HalfCheetah", "a2c"): (3041, 1_000_000),
    ("HalfCheetah", "ppo"): (5819, 1_000_000),
    ("HalfCheetah", "trpo"): (1785, 1_000_000),
    ("HalfCheetah", "sac"): (9535, 1_000_000),
    ("HalfCheetah", "td3"): (9656, 1_000_000),
    ("HalfCheetah", "tqc"): (12090, 1_000_000),
    ("Ant", "ppo"): (1327, 1_000_000),
    ("Ant", "trpo"): (4982, 1_000_000),
    ("Ant", "sac"): (4616, 1_000_000),
    ("Ant", "td3"): (5813, 1_000_000),
    ("Ant", "tqc"): (3339, 1_000_000),
    ("Swimmer", "a2c"): (201, 1_000_000),
    ("Swimmer", "ppo"): (282, 1_000_000),
    ("Swimmer", "trpo"): (366, 1_000_000),
    ("Swimmer", "sac"): (346, 1_000_000),
    ("Swimmer", "td3"): (359, 1_000_000),
    ("Swimmer", "tqc"): (339, 1_000_000),
    ("Pendulum", "a2c"): (-163, 1_000_000),
    ("Pendulum", "ppo"): (-172, 100_000),
    ("Pendulum", "trpo"): (-175, 100_000),
    ("Pendulum", "sac"): (-157, 20_000),
    ("Pendulum", "td3"): (-152, 20_000),
    ("MountainCarContinuous", "a2c"): (91, 100_000),
    ("MountainCarContinuous", "ppo"): (88, 20_000),
    ("MountainCarContinuous", "trpo"): (92, 50_000),
    ("MountainCarContinuous", "sac"): (95, 50_000),
    ("MountainCarContinuous", "td3"): (93, 300_000),
    ("MountainCarContinuous", "tqc"): (64, 50_000),
}


def published(env_id: str, algo: str) -> str:
    """The reference cell for ``env_id`` (any version) and ``algo``: e.g. ``"2410 (1M, v3)"`` or ``"-"``."""
    family = env_id.split("-v")[0]
    entry = PUBLISHED.get((family, algo.lower()))
    if entry is None:
        return "-"
    value, budget = entry
    budget_text = f"{budget // 1_000_000}M" if budget % 1_000_000 == 0 else f"{budget // 1000}k"
    version = "v3" if family not in ("Pendulum", "MountainCarContinuous") else env_id.split("-")[-1]
    return f"{value:g} ({budget_text}, {version})"

"""A self-contained HTML report of one episode: what the agent saw, the past states it retrieved,
what it did there and what they were worth (paper Figures 4 and 5).

MuJoCo states are rendered offscreen (``MUJOCO_GL=egl`` unless set: Mesa's software EGL works with no
display and no GPU) by setting a stored (qpos, qvel) into a separate env. Envs that cannot be
rendered that way, and rows stored without a simulator state, get a small bar plot of their
observation vector on their card instead (the current observation marked on each neighbour's).
Each step shows one row of cards: the current state, the chosen row, then the other neighbours.
Every image is inlined as a base64 PNG: the HTML file is the whole report.
"""

from __future__ import annotations

from sb3_anq.common.rendering import lower_offscreen_quality, use_offscreen_gl

use_offscreen_gl()  # gymnasium reads MUJOCO_GL when its first renderer is made

import base64  # noqa: E402
import html  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import TYPE_CHECKING, Any, ClassVar  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from PIL import Image  # noqa: E402

from sb3_anq.explain.explanation import Explanation, choice_rule  # noqa: E402
from sb3_anq.common.sim_state import is_mujoco  # noqa: E402

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_anq.anq.anq import ANQ

CHOSEN_COLOUR = "#d62728"
OTHER_COLOUR = "#1f77b4"

#: What each observation dimension is, where gymnasium's docs say (keyed by the env id without its
#: version); a dimension count that differs (other env kwargs) falls back to ``obs[i]``.
_JOINTS_2D = ("z of the torso", "angle of the torso")
OBSERVATION_NAMES: dict[str, tuple[str, ...]] = {
    "Pendulum": ("cos(theta)", "sin(theta)", "angular velocity"),
    "MountainCarContinuous": ("position", "velocity"),
    "InvertedPendulum": ("cart position", "pole angle", "cart velocity", "pole angular velocity"),
    "Hopper": (*_JOINTS_2D, "thigh angle", "leg angle", "foot angle", "x velocity of the torso", "z velocity of the torso",
               "angular velocity of the torso", "thigh angular velocity", "leg angular velocity", "foot angular velocity"),
    "Walker2d": (*_JOINTS_2D, "right thigh angle", "right leg angle", "right foot angle", "left thigh angle", "left leg angle",
                 "left foot angle", "x velocity of the torso", "z velocity of the torso", "angular velocity of the torso",
                 "right thigh angular velocity", "right leg angular velocity", "right foot angular velocity",
                 "left thigh angular velocity", "left leg angular velocity", "left foot angular velocity"),
    "HalfCheetah": ("z of the front tip", "angle of the front tip", "back thigh angle", "back shin angle", "back foot angle",
                    "front thigh angle", "front shin angle", "front foot angle", "x velocity of the front tip",
                    "z velocity of the front tip", "angular velocity of the front tip", "back thigh angular velocity",
                    "back shin angular velocity", "back foot angular velocity", "front thigh angular velocity",
                    "front shin angular velocity", "front foot angular velocity"),
}


def observation_names(env_id: str, dim: int) -> list[str]:
    """A name for each of the ``dim`` observation dimensions of ``env_id``: gymnasium's where known, else ``obs[i]``."""
    names = OBSERVATION_NAMES.get(env_id.split("/")[-1].split("-v")[0], ())
    return list(names) if len(names) == dim else [f"obs[{i}]" for i in range(dim)]


def observation_legend(env_id: str, dim: int) -> str:
    """The dimensions of the observation plots, in words (under the cards)."""
    names = observation_names(env_id, dim)
    if names[0] == "obs[0]":
        return f"the bars are obs[0] to obs[{dim - 1}], left to right"
    return "the bars are " + ", ".join(f"{i} {name}" for i, name in enumerate(names))


@dataclass(frozen=True)
class RuleTerms:
    """How the pages name things under an acting rule ("q", "elite" or "elite regression")."""

    rule: str

    @property
    def combines(self) -> bool:
        """The action is a weighted combination of the rows' actions (not one row's own)."""
        return self.rule == "elite regression"

    @property
    def by_distance(self) -> bool:
        """Nearness is the standardised observation distance (the explanation's similarity is minus it)."""
        return self.rule.startswith("elite")

    @property
    def chosen(self) -> str:
        return "largest weight" if self.combines else "chosen"

    @property
    def nearness(self) -> str:
        return "distance" if self.by_distance else "similarity"

    def near(self, similarity: float) -> float:
        """The number shown for a row's nearness: the similarity, or the distance (minus it) under the elite."""
        return -similarity if self.by_distance else similarity

    @property
    def red_row(self) -> str:
        if self.combines:
            return "the row of largest weight in the combination (red)"
        if self.by_distance:
            return "the nearest state of the best episodes, whose action was repeated (red)"
        return "the one retrieved state whose action was repeated (red)"

    DISTANCE_NOTE: ClassVar[str] = (
        "distance: between this state and the row's state, the Euclidean distance of the observations with each "
        "dimension standardised by the memory's mean and standard deviation at the last learning phase "
        "(the explanation's similarity is minus it, so that larger is nearer under every rule)")


def rule_of(explanations: list[Explanation]) -> str:
    """The rule the episode was acted by (the first step with evidence; "q" when none had)."""
    return next((e.rule for e in explanations if not e.random), "q")


def unscale(policy_action_space: Any, scaled: np.ndarray) -> np.ndarray:
    """A scaled action ([-1, 1]) in the env's bounds, as SB3's ``unscale_action``."""
    low, high = policy_action_space.low, policy_action_space.high
    return low + 0.5 * (np.asarray(scaled, dtype=np.float64) + 1.0) * (high - low)


@dataclass(frozen=True)
class ReportSummary:
    path: pathlib.Path
    episode_length: int
    episode_return: float
    sampled_steps: tuple[int, ...]
    n_frames: int  #: images rendered from simulator states
    render_ms_per_frame: float  #: mean, nan when nothing was rendered
    seconds: float


def make_render_env(env_id: str, width: int = 240, height: int = 240, fast: bool = True, **env_kwargs: Any) -> gym.Env:
    """An ``rgb_array`` env for offscreen frames; ``fast`` lowers MuJoCo's shadow and multisample quality."""
    try:
        env = gym.make(env_id, render_mode="rgb_array", width=width, height=height, **env_kwargs)
    except TypeError:  # not a MuJoCo env: no width/height arguments
        env = gym.make(env_id, render_mode="rgb_array", **env_kwargs)
    if fast and is_mujoco(env.unwrapped):
        lower_offscreen_quality(env)
    return env


def _viewers_of(env: gym.Env) -> list[Any]:
    """The offscreen viewers gymnasium's MuJoCo renderer made for ``env`` (none before the first render)."""
    return list((getattr(getattr(env.unwrapped, "mujoco_renderer", None), "_viewers", None) or {}).values())


def close_render_env(env: gym.Env) -> None:
    """
    Close an env made by :func:`make_render_env`, freeing MuJoCo's GL objects in their own context
    first: left to the garbage collector they are freed in whatever context is current then, which
    deletes the framebuffer of the next renderer made in the process (its frames come out black).
    """
    for viewer in _viewers_of(env):
        if hasattr(viewer, "con") and hasattr(viewer, "make_context_current"):
            viewer.make_context_current()
            viewer.con.free()
    env.close()


class StateRenderer:
    """
    Renders MuJoCo simulator states ``concat(qpos, qvel)`` into frames, in an env of its own.

    ``shadows=False`` also drops reflections: about 4x faster on a software renderer (15 against
    58 ms a 128 px Hopper frame), the viewer's setting, where every step of an episode is rendered.
    """

    def __init__(self, env_id: str, width: int, height: int, shadows: bool = True, **env_kwargs: Any):
        self.env = make_render_env(env_id, width, height, **env_kwargs)
        self.unwrapped = self.env.unwrapped
        if not is_mujoco(self.unwrapped):
            self.env.close()
            raise ValueError(f"{env_id} is not a MuJoCo env: its states cannot be rendered.")
        self.env.reset(seed=0)
        self.env.render()  # creates the GL context: not counted in the per-frame time
        if not shadows:
            import mujoco

            for viewer in _viewers_of(self.env):
                viewer.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.nq, self.nv = int(self.unwrapped.model.nq), int(self.unwrapped.model.nv)
        self.seconds = 0.0
        self.n_frames = 0

    def render(self, sim_state: np.ndarray) -> np.ndarray:
        state = np.asarray(sim_state, dtype=np.float64).reshape(-1)
        if state.size != self.nq + self.nv:
            raise ValueError(f"a simulator state of {state.size} floats does not fit this env (qpos {self.nq} + qvel {self.nv}).")
        tic = time.perf_counter()
        self.unwrapped.set_state(state[: self.nq], state[self.nq :])
        frame = np.asarray(self.env.render())
        self.seconds += time.perf_counter() - tic
        self.n_frames += 1
        return frame

    def close(self) -> None:
        close_render_env(self.env)


# ---------------------------------------------------------------------- images
def _png(image: np.ndarray) -> str:
    return image_data_uri(image, "png")


def image_data_uri(image: np.ndarray, image_format: str = "png", quality: int = 80) -> str:
    """An RGB frame as a ``data:`` URI (``png``, or ``jpeg`` at ``quality``: a third of the bytes for frames)."""
    buffer = io.BytesIO()
    options = {"quality": quality} if image_format == "jpeg" else {}
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buffer, format=image_format, **options)
    return f"data:image/{image_format};base64," + base64.b64encode(buffer.getvalue()).decode()


def _figure_png(figure: Figure, tight: bool = True) -> str:
    buffer = io.BytesIO()
    FigureCanvasAgg(figure)
    figure.savefig(buffer, format="png", dpi=100, bbox_inches="tight" if tight else None)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def _observation_card_plot(vector: np.ndarray, colour: str, limit: float, width: int, now: np.ndarray | None = None) -> str:
    """
    One observation vector as bars, ``width`` px wide (a card's picture where there is no frame).

    ``limit``: the y range is [-limit, limit], the same for every card of a step so that they compare;
    ``now``: the current observation, drawn as black ticks over the bars (on the neighbours' cards).
    """
    vector = np.asarray(vector, dtype=np.float64).reshape(-1)
    dim = len(vector)
    figure = Figure(figsize=(width / 100, 0.6 * width / 100), dpi=100, layout="constrained")
    ax = figure.add_subplot()
    x = np.arange(dim)
    ax.bar(x, vector, 0.8, color=colour, alpha=0.85)
    if now is not None:
        ax.scatter(x, np.asarray(now, dtype=np.float64).reshape(-1), marker="_", s=max(20.0, 3000.0 / dim), color="black",
                   linewidths=1.5, zorder=3)
    ax.axhline(0, color="black", linewidth=0.5)
    ax.set_ylim(-limit, limit)
    ax.set_xlim(-0.6, dim - 0.4)
    ax.set_xticks(x if dim <= 12 else x[:: int(np.ceil(dim / 12))])
    ax.tick_params(labelsize=6, length=2, pad=1)
    ax.set_xlabel("observation dimension i (obs[i])", fontsize=6, labelpad=1)
    return _figure_png(figure, tight=False)


def _evidence_plot(explanation: Explanation, shown: list[int]) -> str:
    """
    Left: the actions of the shown rows (bars per action dimension), and under the elite regression
    the action they combine into (black); right: every row's q, or under the regression its weight.
    """
    terms = RuleTerms(explanation.rule)
    figure = Figure(figsize=(6.4, 2.2))
    ax_action, ax_right = figure.subplots(1, 2, gridspec_kw={"width_ratios": [1.3, 1]})
    evidence = explanation.evidence
    dim = len(explanation.action)
    groups = len(shown) + terms.combines
    width = 0.8 / groups
    for i, rank in enumerate(shown):
        row = evidence[rank]
        chosen = rank == explanation.chosen_rank
        ax_action.bar(np.arange(dim) + i * width - 0.4 + width / 2, row.action, width,
                      color=CHOSEN_COLOUR if chosen else OTHER_COLOUR, alpha=1.0 if chosen else 0.35 + 0.5 / (i + 1),
                      label=f"#{rank + 1}" + (f" ({terms.chosen})" if chosen else ""))
    if terms.combines:
        ax_action.bar(np.arange(dim) + len(shown) * width - 0.4 + width / 2, explanation.action, width, color="black",
                      label="action (combined)")
    ax_action.axhline(0, color="black", linewidth=0.5)
    ax_action.set_title("stored actions" + (" and their combination" if terms.combines else " (taken there)"), fontsize=8)
    ax_action.set_xlabel("action dimension", fontsize=7)
    ax_action.set_xticks(np.arange(dim))
    # under the axes (below the x label), where it can cover no bar
    ax_action.legend(fontsize=7, ncol=min(5, groups), loc="upper center", bbox_to_anchor=(0.5, -0.25), frameon=False,
                     borderaxespad=0, handlelength=1.2, columnspacing=1.0)
    ranks = np.arange(1, len(evidence) + 1)
    colours = [CHOSEN_COLOUR if e.rank == explanation.chosen_rank else OTHER_COLOUR for e in evidence]
    if terms.combines:
        ax_right.bar(ranks, explanation.weights, color=colours)
        ax_right.axhline(0, color="black", linewidth=0.5)
        ax_right.set_title(f"weight of each row in the action (by {terms.nearness} rank)", fontsize=8)
    else:
        ax_right.bar(ranks, [e.q for e in evidence], color=colours)
        ax_right.set_title(f"q of each neighbour (by {terms.nearness} rank)", fontsize=8)
    ax_right.set_xticks(ranks)
    for ax in (ax_action, ax_right):
        ax.tick_params(labelsize=7)
    return _figure_png(figure)


def _summary_plot(steps: np.ndarray, nearness: np.ndarray, q: np.ndarray, reward: np.ndarray, sampled: tuple[int, ...],
                  terms: RuleTerms = RuleTerms("q")) -> str:
    figure = Figure(figsize=(8, 4.6))
    axes = figure.subplots(3, 1, sharex=True)
    labels = (f"{terms.nearness} of the {terms.chosen} row", f"q of the {terms.chosen} row", "reward")
    for ax, values, label in zip(axes, (nearness, q, reward), labels):
        ax.plot(steps, values, linewidth=1)
        ax.set_ylabel(label, fontsize=7)
        ax.tick_params(labelsize=7)
        for step in sampled:
            ax.axvline(step, color="grey", linewidth=0.5, linestyle=":")
    axes[-1].set_xlabel("step of the episode (dotted: the steps shown below)", fontsize=7)
    return _figure_png(figure)


# ---------------------------------------------------------------------- the episode
def _sim_state_of(env: gym.Env) -> np.ndarray | None:
    unwrapped = env.unwrapped
    if not is_mujoco(unwrapped):
        return None
    return np.concatenate((unwrapped.data.qpos, unwrapped.data.qvel))


@dataclass(frozen=True)
class Episode:
    """One episode of the deterministic policy, acted from ``explain`` (its action is ``predict``'s)."""

    env_id: str
    explanations: list[Explanation]
    observations: list[np.ndarray]  #: as the env returned them (before any VecNormalize)
    sim_states: list[np.ndarray | None]  #: MuJoCo concat(qpos, qvel) before each step, None elsewhere
    rewards: list[float]

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))


def run_episode(
    model: ANQ,
    env: str | gym.Env,
    vec_normalize: VecNormalize | None = None,
    max_steps: int = 1_000,
    seed: int | None = 0,
    env_kwargs: dict[str, Any] | None = None,
    env_wrapper: Callable[[gym.Env], gym.Env] | None = None,
) -> Episode:
    """Run one episode (at most ``max_steps``) of the deterministic policy; the arguments as :func:`write_report`'s."""
    if max_steps < 1:
        raise ValueError(f"max_steps must be at least 1, got {max_steps}.")
    if not model.memory.is_indexed:
        raise ValueError("this model has no index yet (no learning phase has run): its actions are random and there is no evidence to show.")
    env_id = env if isinstance(env, str) else (env.spec.id if env.spec is not None else type(env.unwrapped).__name__)
    live_env = gym.make(env, **(env_kwargs or {})) if isinstance(env, str) else env
    if env_wrapper is not None and isinstance(env, str):
        live_env = env_wrapper(live_env)
    if live_env.observation_space.shape != model.observation_space.shape:
        raise ValueError(
            f"the env's observations {live_env.observation_space.shape} do not fit the model's {model.observation_space.shape}: "
            "make the env the way the model was trained (wrappers, env kwargs)."
        )
    obs, _ = live_env.reset(seed=seed)
    explanations: list[Explanation] = []
    observations, states, rewards = [], [], []
    for _ in range(max_steps):
        states.append(_sim_state_of(live_env))
        observations.append(np.asarray(obs, dtype=np.float32))
        policy_obs = vec_normalize.normalize_obs(obs) if vec_normalize is not None else obs
        explanation = model.explain(policy_obs)
        explanations.append(explanation)
        obs, reward, terminated, truncated, _ = live_env.step(explanation.action)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    if isinstance(env, str):
        live_env.close()
    return Episode(env_id, explanations, observations, states, rewards)


def episode_facts(model: ANQ, episode: Episode, vec_normalize: VecNormalize | None) -> dict[str, Any]:
    """The table at the top of a report: the env, the episode, the memory, the rule."""
    explanations = episode.explanations
    terms = RuleTerms(rule_of(explanations))
    used = sorted({e.n_neighbors for e in explanations if not e.random})
    what = ("the nearest rows of the best episodes, combined" if terms.combines
            else "the nearest rows of the best episodes" if terms.by_distance else "retrieved by similarity")
    facts: dict[str, Any] = {
        "env": episode.env_id,
        "episode length": len(explanations),
        "episode return": f"{episode.episode_return:.2f}",
        "random actions (no evidence)": sum(e.random for e in explanations),
        "rows in memory": len(model.memory),
        "rows used per choice": f"{', '.join(map(str, used)) or '-'} ({what})",
        "how actions are chosen": choice_rule(model.policy),
    }
    elite = getattr(model.policy.acting_rule, "elite", None)
    if terms.by_distance and elite is not None:
        facts["best episodes (the elite)"] = (f"{elite.n_episodes} episodes, {len(elite)} rows, returns "
                                              f"{elite.returns.min():.1f} to {elite.returns.max():.1f}")
    facts.update({
        "trained for": f"{model.num_timesteps} env steps",
        "simulator states kept": "yes" if model.memory.sim_state_dim else "no",
        "VecNormalize": "yes" if vec_normalize is not None else "no",
    })
    return facts


def write_report(
    model: ANQ,
    env: str | gym.Env,
    path: str | pathlib.Path,
    vec_normalize: VecNormalize | None = None,
    n_samples: int = 6,
    top: int = 3,
    max_steps: int = 1_000,
    seed: int | None = 0,
    width: int = 240,
    height: int = 240,
    render: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    env_wrapper: Callable[[gym.Env], gym.Env] | None = None,
    json_path: str | pathlib.Path | None = None,
) -> ReportSummary:
    """
    Run one episode of the deterministic policy and write an HTML report of it to ``path``.

    :param env: an env id (made with ``env_kwargs``, wrapped by ``env_wrapper``), or a gymnasium env
        whose observations are what the model was trained on (before any VecNormalize)
    :param vec_normalize: VecNormalize statistics the model was trained with (observations are
        normalised with them before ``explain``)
    :param n_samples: steps of the episode shown in detail (evenly spaced)
    :param top: retrieved rows shown per step (the most similar ones; the chosen row always)
    :param render: False: show observation vectors even for MuJoCo envs
    :param json_path: also write every step's explanation (``Explanation.to_dict``) there
    """
    started = time.perf_counter()
    if n_samples < 1 or top < 1:
        raise ValueError(f"n_samples and top must be at least 1, got {n_samples}, {top}.")
    episode = run_episode(model, env, vec_normalize, max_steps, seed, env_kwargs, env_wrapper)
    env_id, explanations, observations, states, rewards = (
        episode.env_id, episode.explanations, episode.observations, episode.sim_states, episode.rewards)
    length = len(explanations)
    sampled = tuple(sorted({int(round(x)) for x in np.linspace(0, length - 1, min(n_samples, length))}))
    terms = RuleTerms(rule_of(explanations))

    # 2. Pictures: the sampled steps and their retrieved states.
    renderer = None
    if render and states[0] is not None:
        renderer = StateRenderer(env_id, width, height, **(env_kwargs or {}))
    sections = []
    for step in sampled:
        sections.append(_step_section(step, explanations[step], observations[step], states[step], rewards[step], renderer, top, width,
                                      model.action_space, env_id))
    if renderer is not None:
        renderer.close()

    chosen_nearness = np.array([terms.near(e.chosen.similarity) if e.chosen else np.nan for e in explanations])
    chosen_q = np.array([e.chosen.q if e.chosen else np.nan for e in explanations])
    summary_png = _summary_plot(np.arange(length), chosen_nearness, chosen_q, np.array(rewards), sampled, terms)
    episode_return = episode.episode_return
    n_frames = renderer.n_frames if renderer is not None else 0
    render_ms = 1e3 * renderer.seconds / n_frames if renderer is not None and n_frames else float("nan")

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    facts = episode_facts(model, episode, vec_normalize)
    path.write_text(_page(env_id, facts, summary_png, sections, width, terms), encoding="utf-8")
    if json_path is not None:
        pathlib.Path(json_path).write_text(json.dumps([e.to_dict() for e in explanations]), encoding="utf-8")
    return ReportSummary(path, length, episode_return, sampled, n_frames, render_ms, time.perf_counter() - started)


def _step_section(
    step: int,
    explanation: Explanation,
    observation: np.ndarray,
    state: np.ndarray | None,
    reward: float,
    renderer: StateRenderer | None,
    top: int,
    width: int = 240,
    action_space: Any = None,
    env_id: str = "",
) -> str:
    """One step: a row of cards (now, the chosen row, the other shown rows), how the action was formed, the charts, the words."""
    if explanation.random:
        return f"<section><h2>Step {step}</h2><pre>{html.escape(str(explanation))}</pre></section>"
    terms = RuleTerms(explanation.rule)
    shown = list(range(min(top, len(explanation.evidence))))
    if explanation.chosen_rank not in shown:
        shown.append(explanation.chosen_rank)  # type: ignore[arg-type]
    # the chosen row right after the current state, then the others by similarity
    card_ranks = [explanation.chosen_rank] + [rank for rank in shown if rank != explanation.chosen_rank]
    rows = [explanation.evidence[rank] for rank in card_ranks]
    weights = explanation.weights
    n_used = len(explanation.evidence)

    def frame_of(sim_state: np.ndarray | None) -> str | None:
        if renderer is None or sim_state is None or sim_state.size != renderer.nq + renderer.nv:
            return None
        return _png(renderer.render(sim_state))

    vectors = [np.asarray(observation, dtype=np.float64).reshape(-1)] + [np.asarray(r.observation, dtype=np.float64).reshape(-1) for r in rows]
    limit = 1.1 * max(float(np.max(np.abs(np.concatenate(vectors)))), 1e-6)

    def picture(sim_state: np.ndarray | None, vector: np.ndarray, kind: str, colour: str, now: np.ndarray | None) -> str:
        frame = frame_of(sim_state)
        if frame is not None:
            return f'<img alt="{kind}" src="{frame}">'
        plot = _observation_card_plot(vector, colour, limit, width, now)
        return f'<img class="obs" alt="observation vector ({kind})" src="{plot}">'

    how = (f"= clip(&Sigma; weight &times; action) of the {n_used} rows below" if terms.combines
           else f"= the stored action of #{explanation.chosen_rank + 1}")  # type: ignore[operator]
    cards = [_card(picture(state, vectors[0], "now", "#444444", None),
                   f"now (step {step})<br>action {_fmt(explanation.action, 3)}<br>{how}<br>reward {reward:.3f}", "now")]
    for row, vector in zip(rows, vectors[1:]):
        chosen = row.rank == explanation.chosen_rank
        kind = "chosen" if chosen else "other"
        if terms.combines:
            action = f"weight {weights[row.rank]:.4f}<br>stored action {_fmt(row.action, 3)}" + (
                f"<br>(one of the {n_used} combined: not the action taken)" if chosen else "")
        else:
            action = f"action {_fmt(row.action)}" + (" (the action taken)" if chosen else "")
        caption = (
            f"#{row.rank + 1}{' ' + terms.chosen if chosen else ''}: key {row.key}<br>"
            f"{terms.nearness} {terms.near(row.similarity):.4f}<br>"
            f"q {row.q:.3f}, reward {row.reward:.3f}<br>{action}<br>"
            f"episode {row.episode_id}, step {row.episode_step}<br>timestep {row.timestep}"
        )
        cards.append(_card(picture(row.sim_state, vector, kind, CHOSEN_COLOUR if chosen else OTHER_COLOUR, vectors[0]), caption, kind))
    parts = [f"<section><h2>Step {step}</h2>", '<div class="cards">', *cards, "</div>"]
    if any('class="obs"' in card for card in cards):
        legend = observation_legend(env_id, len(vectors[0])) if env_id else "one bar per observation dimension"
        parts.append(f'<p class="note">Observation plots: {html.escape(legend)}; black ticks: the current state.</p>')
    parts.append(_combination_table(explanation, action_space))
    parts.append(f'<img class="plot" alt="actions and q of step {step}" src="{_evidence_plot(explanation, shown)}">')
    parts.append(f"<details><summary>The answer in words</summary><pre>{html.escape(str(explanation))}</pre></details></section>")
    return "\n".join(parts)


def _combination_table(explanation: Explanation, action_space: Any) -> str:
    """
    How the action was formed from the rows, with every number needed to redo it: each row's weight
    and stored action; under the elite regression the weighted sum and its clip to the bounds.
    """
    terms = RuleTerms(explanation.rule)
    weights = explanation.weights
    head = (f"<tr><th>rank</th><th>key</th><th>{terms.nearness}</th><th>q</th><th>weight</th>"
            f"<th>stored action</th>{'<th>weight &times; action</th>' if terms.combines else ''}</tr>")
    body = []
    for row, weight in zip(explanation.evidence, weights.tolist()):
        chosen = row.rank == explanation.chosen_rank
        product = f'<td>{_fmt(weight * row.action, 4)}</td>' if terms.combines else ""
        body.append(
            f'<tr class="row{" chosen" if chosen else ""}" data-key="{row.key}"><td>{row.rank + 1}{" *" if chosen else ""}</td>'
            f'<td>{row.key}</td><td>{terms.near(row.similarity):.4f}</td><td>{row.q:.3f}</td>'
            f'<td class="weight">{weight:.4f}</td><td class="stored-action">{_fmt(row.action, 4)}</td>{product}</tr>')
    n = len(explanation.evidence)
    if terms.combines and action_space is not None and explanation.weighted_sum is not None:
        low, high = action_space.low, action_space.high
        before_clip = explanation.weighted_sum if explanation.correction is None else explanation.weighted_sum + explanation.correction
        total = unscale(action_space, explanation.weighted_sum)
        clipped = bool((np.abs(before_clip) > 1).any())
        correction = "" if explanation.correction is None else (
            f", plus the linear correction of the state M z = <b class=\"correction\">{_fmt(explanation.correction * (high - low) / 2, 4)}</b> "
            "(z: the state standardised by the best episodes' statistics; M: learnt by random search from the exploring "
            f"episodes' returns) = {_fmt(unscale(action_space, before_clip), 4)}")
        summary = (
            f'<p class="combination">The action is a weighted combination of the stored actions of these {n} rows '
            "(a locally weighted linear regression of the action on the state, evaluated at this state; the weights "
            f"sum to {weights.sum():.4f}): &Sigma; weight &times; stored action = "
            f'<b class="weighted-sum">{_fmt(total, 4)}</b>{correction}, clipped to the action bounds {_bounds(low, high)}'
            f'{"" if clipped else " (nothing to clip)"}: the action taken, <b class="action">{_fmt(explanation.action, 4)}</b>. '
            f"The row of largest weight (*, red) is #{explanation.chosen_rank + 1}; its own stored action is not the action.</p>")  # type: ignore[operator]
        plus = "" if explanation.correction is None else " + M z"
        sum_row = (f'<tr class="sum"><td colspan="6">&Sigma; weight &times; action{plus}, then clipped to the bounds</td>'
                   f'<td>{_fmt(unscale(action_space, before_clip), 4)} &rarr; {_fmt(explanation.action, 4)}</td></tr>')
        body.append(sum_row)
    else:
        best = explanation.chosen
        assert best is not None
        which = (f"the nearest of the {n} nearest states of the best episodes" if terms.by_distance
                 else f"the highest q (q = {best.q:.3f}) among the {n} neighbours")
        summary = (f'<p class="combination">The action is the stored action of row #{best.rank + 1} (*, red; weight 1, '
                   f'every other row 0), {which}: <b class="action">{_fmt(explanation.action, 4)}</b>.</p>')
    note = f'<p class="note">{html.escape(terms.DISTANCE_NOTE)}.</p>' if terms.by_distance else ""
    return (f'<div class="how"><h3>How the action was formed</h3>{summary}'
            f'<table class="rows">{head}{"".join(body)}</table>{note}</div>')


def _bounds(low: np.ndarray, high: np.ndarray) -> str:
    """The action bounds: ``[low, high]`` when every dimension has the same, else per dimension."""
    low, high = np.asarray(low).reshape(-1), np.asarray(high).reshape(-1)
    if (low == low[0]).all() and (high == high[0]).all():
        return f"[{low[0]:.2f}, {high[0]:.2f}]" + (" in every dimension" if len(low) > 1 else "")
    return f"{_fmt(low)} to {_fmt(high)}"


def _card(picture: str, caption: str, kind: str) -> str:
    return f'<figure class="{kind}">{picture}<figcaption>{caption}</figcaption></figure>'


def _fmt(values: np.ndarray, digits: int = 2) -> str:
    return html.escape("[" + ", ".join(f"{v:.{digits}f}" for v in np.asarray(values).reshape(-1)) + "]")


def _page(env_id: str, facts: dict[str, Any], summary_png: str, sections: list[str], card_width: int = 240,
          terms: RuleTerms = RuleTerms("q")) -> str:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in facts.items())
    how = ("the rows it combined (red: the one of largest weight; blue: the others most similar), with their weights, "
           "stored actions and q values, and the sum they make" if terms.combines
           else f"{terms.red_row} and the other most similar retrieved states (blue), with their actions and q values")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Why? ANQ on {html.escape(env_id)}</title>
<style>
body {{ font-family: sans-serif; max-width: 1600px; margin: 1em auto; padding: 0 12px; color: #222; }}
p {{ max-width: 80ch; }}
table {{ border-collapse: collapse; }} th, td {{ text-align: left; padding: 2px 10px; border-bottom: 1px solid #ddd; }}
/* one row: cards shrink to fit the width, and scroll sideways (the chosen one comes second) past ~10 */
.cards {{ display: flex; flex-wrap: nowrap; gap: 8px; overflow-x: auto; align-items: flex-start; }}
figure {{ margin: 0; padding: 4px; border: 3px solid #ccc; font-size: 11px; flex: 0 1 {card_width}px; min-width: 120px; overflow-wrap: anywhere; }}
figure img {{ display: block; width: 100%; max-width: {card_width}px; height: auto; }}
figure.now {{ border-color: #222; }} figure.chosen {{ border-color: {CHOSEN_COLOUR}; }} figure.other {{ border-color: #9ecae1; }}
p.note {{ font-size: 11px; color: #555; margin: 4px 0; }}
div.how h3 {{ font-size: 14px; margin: 8px 0 2px; }} div.how p.combination {{ font-size: 13px; margin: 2px 0 4px; max-width: 110ch; }}
table.rows {{ font-size: 11px; }} table.rows td {{ padding: 1px 8px; font-variant-numeric: tabular-nums; }}
table.rows tr.chosen td {{ color: {CHOSEN_COLOUR}; font-weight: bold; }} table.rows tr.sum td {{ border-top: 2px solid #888; font-weight: bold; }}
img.plot {{ display: block; margin-top: 6px; max-width: 100%; }}
pre {{ font-size: 11px; background: #f6f6f6; padding: 6px; overflow-x: auto; }}
section {{ margin-top: 1.5em; border-top: 1px solid #aaa; }}
</style></head><body>
<h1>Why did the agent act as it did? ANQ on {html.escape(env_id)}</h1>
<p>ANQ's policy is its memory: {html.escape(facts["how actions are chosen"])}. Below, for a few steps of one episode of
the deterministic policy: the current state (black), {how}; under the cards, how the action was formed from the rows.</p>
<table>{rows}</table>
<h2>The evidence over the episode</h2>
<img class="plot" alt="summary of the episode" src="{summary_png}">
{''.join(sections)}
</body></html>
"""

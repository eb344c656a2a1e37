"""A self-contained HTML report of one episode: what the agent saw, the past states it retrieved,
what it did there and what they were worth (paper Figures 4 and 5).

One episode of the deterministic policy (:mod:`~sb3_anq.explain.episode`); a few evenly spaced steps
of it, each a row of cards (the current state, the chosen row, then the other neighbours), pictured
as rendered MuJoCo frames (:mod:`~sb3_anq.explain.render`) or, where there is no simulator state,
small bar plots of the observation vector; under the cards how the rule formed the action, in the
rule's words (:mod:`~sb3_anq.explain.wording`), and the charts. Every image is inlined as a base64
PNG: the HTML file is the whole report.
"""

from __future__ import annotations

from sb3_anq.explain.render import StateRenderer, image_data_uri  # first: it sets MUJOCO_GL before any renderer

import base64  # noqa: E402
import html  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import TYPE_CHECKING, Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from sb3_anq.explain.episode import episode_facts, run_episode  # noqa: E402
from sb3_anq.explain.explanation import Explanation  # noqa: E402
from sb3_anq.explain.wording import (  # noqa: E402
    CHOSEN_COLOUR,
    OTHER_COLOUR,
    Terms,
    combination_html,
    episode_terms,
    fmt,
    observation_legend,
)

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_anq.anq.anq import ANQ


@dataclass(frozen=True)
class ReportSummary:
    path: pathlib.Path
    episode_length: int
    episode_return: float
    sampled_steps: tuple[int, ...]
    n_frames: int  #: images rendered from simulator states
    render_ms_per_frame: float  #: mean, nan when nothing was rendered
    seconds: float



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
    terms = Terms.of(explanation)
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
                  terms: Terms) -> str:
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


# ---------------------------------------------------------------------- the report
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
    terms = episode_terms(explanations, model.policy.acting_rule)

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
    terms = Terms.of(explanation)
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
        return image_data_uri(renderer.render(sim_state), "png")

    vectors = [np.asarray(observation, dtype=np.float64).reshape(-1)] + [np.asarray(r.observation, dtype=np.float64).reshape(-1) for r in rows]
    limit = 1.1 * max(float(np.max(np.abs(np.concatenate(vectors)))), 1e-6)

    def picture(sim_state: np.ndarray | None, vector: np.ndarray, kind: str, colour: str, now: np.ndarray | None) -> str:
        frame = frame_of(sim_state)
        if frame is not None:
            return f'<img alt="{kind}" src="{frame}">'
        plot = _observation_card_plot(vector, colour, limit, width, now)
        return f'<img class="obs" alt="observation vector ({kind})" src="{plot}">'

    plus = "" if explanation.correction is None else f" + {html.escape(terms.words.correction)}"
    how = (f"= clip(&Sigma; weight &times; scaled action{plus}) of the {n_used} rows below" if terms.combines
           else f"= the stored action of #{explanation.chosen_rank + 1}")  # type: ignore[operator]
    cards = [_card(picture(state, vectors[0], "now", "#444444", None),
                   f"now (step {step})<br>action {fmt(explanation.action, 3)}<br>{how}<br>reward {reward:.3f}", "now")]
    for row, vector in zip(rows, vectors[1:]):
        chosen = row.rank == explanation.chosen_rank
        kind = "chosen" if chosen else "other"
        if terms.combines:
            action = f"weight {weights[row.rank]:.4f}<br>stored action {fmt(row.action, 3)}" + (
                f"<br>(one of the {n_used} combined: not the action taken)" if chosen else "")
        else:
            action = f"action {fmt(row.action)}" + (" (the action taken)" if chosen else "")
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
    and stored action (in the env's bounds, and where the rule combines rows scaled to [-1, 1] with
    weight times it), the sentence that makes the action of them, and the rule's nearness.
    """
    terms = Terms.of(explanation)
    weights, columns = explanation.weights, list(explanation.row_values)
    combines = terms.combines
    head = (f"<tr><th>rank</th><th>key</th><th>{html.escape(terms.nearness)}</th><th>q</th><th>weight</th>"
            "<th>stored action (env's bounds)</th>"
            + ("<th>stored action (scaled)</th><th>weight &times; scaled action</th>" if combines else "")
            + "".join(f"<th>{html.escape(name)}</th>" for name in columns) + "</tr>")
    body = []
    for row, weight in zip(explanation.evidence, weights.tolist()):
        chosen = row.rank == explanation.chosen_rank
        scaled = (f'<td class="stored-scaled">{fmt(row.scaled_action, 4)}</td><td>{fmt(weight * row.scaled_action, 4)}</td>'
                  if combines else "")
        values = "".join(f"<td>{explanation.row_values[name][row.rank]:.3f}</td>" for name in columns)
        body.append(
            f'<tr class="row{" chosen" if chosen else ""}" data-key="{row.key}"><td>{row.rank + 1}{" *" if chosen else ""}</td>'
            f'<td>{row.key}</td><td>{terms.near(row.similarity):.4f}</td><td>{row.q:.3f}</td>'
            f'<td class="weight">{weight:.4f}</td><td class="stored-action">{fmt(row.action, 4)}</td>{scaled}{values}</tr>')
    if combines:
        assert explanation.weighted_sum is not None and explanation.scaled_action is not None
        plus = "" if explanation.correction is None else f" + {html.escape(terms.words.correction)}"
        before_clip = explanation.weighted_sum if explanation.correction is None else explanation.weighted_sum + explanation.correction
        body.append(f'<tr class="sum"><td colspan="7">&Sigma; weight &times; scaled action{plus}, clipped to [-1, 1], in the env\'s bounds</td>'
                    f"<td>{fmt(before_clip, 4)} &rarr; {fmt(explanation.scaled_action, 4)} &rarr; {fmt(explanation.action, 4)}</td>"
                    + "<td></td>" * len(columns) + "</tr>")
    note = f'<p class="note">{html.escape(terms.words.nearness_note)}.</p>' if terms.words.nearness_note else ""
    return (f'<div class="how">{combination_html(explanation, action_space)}'
            f'<table class="rows">{head}{"".join(body)}</table>{note}</div>')


def _card(picture: str, caption: str, kind: str) -> str:
    return f'<figure class="{kind}">{picture}<figcaption>{caption}</figcaption></figure>'


def _page(env_id: str, facts: dict[str, Any], summary_png: str, sections: list[str], card_width: int, terms: Terms) -> str:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in facts.items())
    how = ("the rows it combined (red: the one of largest weight; blue: the others most similar), with their weights, "
           "stored actions and q values, and the sum they make (in scaled units: the action bounds mapped to [-1, 1], "
           "where the rule computes)" if terms.combines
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
div.how p.combination {{ font-size: 13px; margin: 2px 0 4px; max-width: 110ch; }}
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
"""An interactive, self-contained HTML viewer of one episode: scrub the steps, open any neighbour's
own stored episode, and see what forgetting a row would change (issue 20; paper Figures 4 and 5).

The page is one file: the script, the data (JSON) and every frame (JPEG ``data:`` URIs) inline, so
it opens from ``file://`` and can be mailed. It walks the rooms the static report walks: one episode
(:mod:`~sb3_anq.explain.episode`), frames from :class:`~sb3_anq.explain.render.StateRenderer`
(once per memory row and once per step), the rule's words and the sentence that forms each action
(:mod:`~sb3_anq.explain.wording`); observation plots are drawn by the page itself from the
embedded vectors.

"What if this row were forgotten" is computed when the file is written, by the very code a user
would run, ``memory.forget([key])`` then ``explain(observation)``, on a copy of the policy whose
memory shares the stored rows and the index and has liveness of its own (``KeyValueMemory.shadow``:
the user's model is never touched). The cost is one copy and one forget per distinct
row covered: ``forget_rows`` rows per step (the chosen row first, then the most similar others), at
every step by default, or at ``forget_steps`` evenly spaced steps; where the time of one forget
measured first says every step would take more than ``forget_budget_s``, as many evenly spaced steps
as fit.
"""

from __future__ import annotations

import copy
import html
import json
import pathlib
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import gymnasium as gym
import numpy as np

from sb3_anq.explain.episode import Episode, episode_facts, run_episode
from sb3_anq.explain.explanation import Explanation, explain
from sb3_anq.explain.render import StateRenderer, image_data_uri
from sb3_anq.explain.wording import CHOSEN_COLOUR, OTHER_COLOUR, combination_html, observation_names

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_anq.anq.anq import ANQ
    from sb3_anq.anq.policies import ANQPolicy

#: Columns of a memory row the page shows (its frame aside).
ROW_COLUMNS = ("observation", "action", "reward", "q", "episode_id", "episode_step", "timestep")

#: The words of a rule's description the page uses (``RuleDescription``), by the page's names.
PAGE_WORDS = {"evidence": "evidence", "chosen": "chosen", "weights": "weights", "nearness": "nearness",
              "nearnessSign": "nearness_sign", "nearnessNote": "nearness_note", "correction": "correction"}


@dataclass(frozen=True)
class ViewerSummary:
    path: pathlib.Path
    episode_length: int
    episode_return: float
    n_rows: int  #: memory rows shown in the page (the neighbours, their episodes' context, the counterfactual choices)
    memory_rows: int  #: rows in the memory (live)
    n_frames: int  #: images rendered from simulator states
    render_ms_per_frame: float  #: mean, nan when nothing was rendered
    forget_steps: int  #: steps with a "what if forgotten" answer
    forget_rows: int  #: rows covered per such step (at most)
    n_reindexes: int  #: forget calls (one index build each) on the copy
    forget_seconds: float
    size_bytes: int
    seconds: float


def write_viewer(
    model: ANQ,
    env: str | gym.Env,
    path: str | pathlib.Path,
    vec_normalize: VecNormalize | None = None,
    top: int = 3,
    max_steps: int = 1_000,
    seed: int | None = 0,
    width: int = 128,
    height: int = 128,
    render: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    env_wrapper: Callable[[gym.Env], gym.Env] | None = None,
    json_path: str | pathlib.Path | None = None,
    context: int = 10,
    context_stride: int = 5,
    forget_rows: int = 1,
    forget_steps: int | None = None,
    jpeg_quality: int = 75,
    shadows: bool = False,
    forget_budget_s: float | None = None,
) -> ViewerSummary:
    """
    Run one episode of the deterministic policy and write the interactive viewer of it to ``path``.

    The arguments shared with :func:`~sb3_anq.explain.report.write_report` mean the same; and:

    :param top: neighbours shown as cards per step (the most similar; the chosen row always)
    :param context: rows of a neighbour's own episode shown each side of it when it is clicked
    :param context_stride: in that context, frames for the rows at episode steps that are a multiple
        of it (and for rows rendered anyway); the others are shown as observation plots
    :param forget_rows: rows per step whose forgetting is precomputed (the chosen row first, then
        the most similar others); 0 for none
    :param forget_steps: precompute them at this many evenly spaced steps, a cap (None: every step,
        unless the time of one copy and forget, measured first, says that takes more than
        ``forget_budget_s``: then as many evenly spaced steps as fit)
    :param jpeg_quality: of the frames (JPEG)
    :param shadows: render MuJoCo's shadows and reflections (4x the render time: off by default)
    :param forget_budget_s: seconds of forget calls the default coverage may take (None:
        ``FORGET_BUDGET_S``); ignored when ``forget_steps`` is given
    """
    started = time.perf_counter()
    if top < 1 or context < 0 or context_stride < 1 or forget_rows < 0:
        raise ValueError(f"top and context_stride must be at least 1, context and forget_rows at least 0; got {top}, "
                         f"{context_stride}, {context}, {forget_rows}.")
    episode = run_episode(model, env, vec_normalize, max_steps, seed, env_kwargs, env_wrapper)
    explanations, length = episode.explanations, len(episode.explanations)

    # 1. What forgetting each covered row would change, on a copy.
    tic = time.perf_counter()
    if forget_steps is None and forget_rows:
        forget_steps = _affordable_steps(model.policy, length, forget_rows, FORGET_BUDGET_S if forget_budget_s is None else forget_budget_s)
    covered_steps = _evenly_spaced(length, forget_steps)
    forgotten, n_reindexes = forget_each(model.policy, explanations, covered_steps, forget_rows)
    forget_seconds = time.perf_counter() - tic

    # 2. The memory rows the page shows; 3. their frames.
    memory = model.memory
    shown = _shown_rows(model, explanations, forgotten, top, context)
    renderer = None
    if render and episode.sim_states[0] is not None and memory.sim_state_dim:
        renderer = StateRenderer(episode.env_id, width, height, shadows=shadows, **(env_kwargs or {}))
    frames, step_frames, row_frames = _frames(renderer, episode, shown, context_stride, jpeg_quality)
    data = _viewer_data(model, episode, shown, step_frames, row_frames, forgotten, top, forget_rows,
                        len(covered_steps) if forget_rows else 0)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    facts = episode_facts(model, episode, vec_normalize)
    facts["rows shown in this page"] = len(shown.keys)
    facts["what if forgotten"] = (f"{forget_rows} row(s) per step at {len(covered_steps)} of {length} steps "
                                  f"({n_reindexes} forget calls on a copy, {forget_seconds:.1f} s)") if forget_rows else "not computed"
    page = _page(episode.env_id, facts, json.dumps(data, separators=(",", ":")), json.dumps(frames, separators=(",", ":")))
    path.write_text(page, encoding="utf-8")
    if json_path is not None:
        pathlib.Path(json_path).write_text(json.dumps([e.to_dict() for e in explanations]), encoding="utf-8")
    n_frames = renderer.n_frames if renderer is not None else 0
    render_ms = 1e3 * renderer.seconds / n_frames if renderer is not None and n_frames else float("nan")
    return ViewerSummary(path, length, episode.episode_return, len(shown.keys), len(memory), n_frames, render_ms, len(covered_steps) if forget_rows else 0,
                         forget_rows, n_reindexes, forget_seconds, path.stat().st_size, time.perf_counter() - started)


def _viewer_data(model: ANQ, episode: Any, shown: _ShownRows, step_frames: list[int], row_frames: dict[int, int],
                 forgotten: dict[int, dict[int, dict[str, Any]]], top: int, forget_rows: int, forget_steps: int) -> dict[str, Any]:
    """The page's data: the episode's steps, the rows shown and how the rule formed each action."""
    explanations, length, memory = episode.explanations, len(episode.explanations), model.memory
    row_keys, columns, contexts = shown.keys, shown.columns, shown.contexts
    observation_dim = int(np.prod(model.observation_space.shape))
    return {
        "env": episode.env_id,
        "observationDim": observation_dim,
        "observationNames": observation_names(episode.env_id, observation_dim),
        "actionDim": len(explanations[0].action),
        "actionLow": _rounded(model.action_space.low),
        "actionHigh": _rounded(model.action_space.high),
        # each rule's words, by its name (a step's "rule"; after a forget the rule deciding may be another)
        "rules": _rule_words([e for e in explanations if not e.random] + [answer["explanation"] for answers in forgotten.values()
                                                                           for answer in answers.values()]),
        "memoryRows": len(memory),
        "top": top,
        "forgetRows": forget_rows,
        "forgetSteps": forget_steps,
        "colours": {"chosen": CHOSEN_COLOUR, "other": OTHER_COLOUR},
        "steps": [_step_data(step, episode, step_frames[step], forgotten.get(step, {}), top, model.action_space) for step in range(length)],
        "rows": _rows_data(row_keys, columns, row_frames, contexts),
    }


def _rule_words(explanations: list[Explanation]) -> dict[str, dict[str, Any]]:
    """The page's words of each rule that decided one of ``explanations`` (the first description of each name)."""
    words: dict[str, dict[str, Any]] = {}
    for explanation in explanations:
        if not explanation.random and explanation.rule not in words:
            words[explanation.rule] = {page: getattr(explanation.description, name) for page, name in PAGE_WORDS.items()}
    return words


class _ShownRows(NamedTuple):
    keys: np.ndarray  #: every memory row the page shows, sorted
    columns: dict[str, np.ndarray]  #: their columns (actions in the env's bounds)
    contexts: dict[int, list[int]]  #: each evidence row's episode context
    framed: set[int]  #: the rows with a frame of their own: cards and counterfactual choices


def _shown_rows(model: ANQ, explanations: list[Explanation], forgotten: dict[int, dict[int, dict[str, Any]]],
                top: int, context: int) -> _ShownRows:
    """The memory rows the page shows: cards, every neighbour's numbers, their episodes' context."""
    memory = model.memory
    card_keys = {e.evidence[rank].key for e in explanations for rank in _card_ranks(e, top)}
    evidence_keys = {row.key for e in explanations for row in e.evidence}
    counterfactual_keys = {answer["chosen"] for answers in forgotten.values() for answer in answers.values() if answer["chosen"] >= 0}
    contexts = _episode_context(memory, sorted(evidence_keys | counterfactual_keys), context)
    row_keys = np.array(sorted(evidence_keys | counterfactual_keys | {k for keys in contexts.values() for k in keys}), dtype=np.int64)
    fields = ROW_COLUMNS + (("sim_state",) if memory.sim_state_dim else ())
    columns = memory.get(row_keys, fields=fields) if len(row_keys) else {}
    if len(row_keys):  # in the env's bounds, as explanations give them, and scaled to [-1, 1], as the memory keeps them
        columns["scaled_action"] = columns["action"]
        columns["action"] = model.policy.unscale_action(columns["action"])
    return _ShownRows(row_keys, columns, contexts, card_keys | counterfactual_keys)


def _frames(renderer: StateRenderer | None, episode: Any, shown: _ShownRows, context_stride: int,
            jpeg_quality: int) -> tuple[list[str], list[int], dict[int, int]]:
    """
    Frames of every step's state, every card's row, every counterfactual choice, and in the episodes
    around those (not around every neighbour of the table: plots there) the rows on the stride.
    """
    frames: list[str] = []
    step_frames: list[int] = [-1] * len(episode.explanations)
    row_frames: dict[int, int] = {}
    if renderer is None:
        return frames, step_frames, row_frames
    for step, state in enumerate(episode.sim_states):
        step_frames[step] = _add_frame(frames, renderer, state, jpeg_quality)
    position = {key: i for i, key in enumerate(shown.keys.tolist())}
    steps_of_rows = shown.columns["episode_step"]
    on_stride = {k for key in shown.framed for k in shown.contexts[key] if steps_of_rows[position[k]] % context_stride == 0}
    for key in sorted(shown.framed | on_stride):
        row_frames[key] = _add_frame(frames, renderer, shown.columns["sim_state"][position[key]], jpeg_quality)
    renderer.close()
    return frames, step_frames, row_frames


# ---------------------------------------------------------------------- what if a row were forgotten
def forgetting_copy(policy: ANQPolicy) -> ANQPolicy:
    """A copy of ``policy`` to forget rows on: its own encoder and acting rule, and a shadow of the
    memory (the stored rows and the index shared, liveness of its own: ``KeyValueMemory.shadow``)."""
    memory = policy.memory
    if memory is None:
        return copy.deepcopy(policy)
    return copy.deepcopy(policy, {id(memory): memory.shadow()})


def forget_each(
    policy: ANQPolicy, explanations: list[Explanation], steps: list[int], rows_per_step: int
) -> tuple[dict[int, dict[int, dict[str, Any]]], int]:
    """
    For each of ``steps`` and each of its first ``rows_per_step`` rows (the chosen one, then the most
    similar others): the explanation of that step's observation after ``forget([row])``.

    Runs on a deep copy of ``policy``: for each distinct row, on a fresh copy of its memory,
    ``memory.forget([row])`` (the code of ``ANQ.forget``: the row dropped, the index rebuilt) and
    ``explain`` (the code of ``ANQ.explain``) for every step that covers it.

    :return: ``({step: {row: answer}}, forget calls made)``; an answer holds the action, whether it
        is the same as the step's, the chosen row's key (-1: random), its q, similarity and weight
        (None where the rule took one row's action), the retrieved keys, and the explanation itself
    """
    covers: dict[int, list[int]] = defaultdict(list)
    for step in steps:
        explanation = explanations[step]
        if explanation.random or rows_per_step == 0:
            continue
        ranks = [explanation.chosen_rank] + [r for r in range(len(explanation.evidence)) if r != explanation.chosen_rank]
        for rank in ranks[:rows_per_step]:
            covers[explanation.evidence[rank].key].append(step)
    answers: dict[int, dict[int, dict[str, Any]]] = defaultdict(dict)
    if not covers:
        return answers, 0
    for key in sorted(covers):
        shadow = forgetting_copy(policy)
        shadow.forget([key])  # the code of ANQ.forget
        for step in covers[key]:
            without = explain(shadow, explanations[step].observation)
            chosen = without.chosen
            answers[step][key] = {
                "action": without.action.tolist(),
                "same": bool(np.array_equal(without.action, explanations[step].action)),
                "chosen": -1 if chosen is None else chosen.key,
                "rule": without.rule,
                "explanation": without,
                "weight": None if chosen is None or not without.combines else chosen.weight,
                "used": len(without.evidence),
                "q": None if chosen is None else chosen.q,
                "similarity": None if chosen is None else chosen.similarity,
                "evidence": [row.key for row in without.evidence],
            }
    return answers, len(covers)


#: The default "what if forgotten" coverage fits in about this many seconds of forget calls.
FORGET_BUDGET_S = 60.0


def _affordable_steps(policy: ANQPolicy, length: int, rows_per_step: int, budget_s: float = FORGET_BUDGET_S) -> int:
    """
    How many steps' rows fit in ``budget_s``, from the time of what ``forget_each`` does per row
    (a copy of the policy, one forget) measured once: every step where forget is cheap.
    """
    if budget_s == float("inf"):
        return length
    tic = time.perf_counter()
    shadow = forgetting_copy(policy)
    shadow.forget(shadow.memory.live_keys()[:1])  # type: ignore[union-attr]
    per_row = time.perf_counter() - tic
    return max(1, min(length, int(budget_s / (per_row * rows_per_step))))


def _evenly_spaced(length: int, count: int | None) -> list[int]:
    if count is None or count >= length:
        return list(range(length))
    return sorted({int(round(x)) for x in np.linspace(0, length - 1, max(count, 0))})


# ---------------------------------------------------------------------- rows, frames, data
def _card_ranks(explanation: Explanation, top: int) -> list[int]:
    """The chosen row first, then the ``top`` most similar others (the static report's order)."""
    if explanation.random:
        return []
    return [explanation.chosen_rank] + [r for r in range(min(top, len(explanation.evidence))) if r != explanation.chosen_rank]  # type: ignore[list-item]


def _episode_context(memory: Any, keys: list[int], context: int) -> dict[int, list[int]]:
    """For each of ``keys``: the live rows of its episode within ``context`` steps of it, in step order."""
    if not keys:
        return {}
    live = memory.live_keys()
    stored = memory.get(live, fields=("episode_id", "episode_step"))
    span = int(stored["episode_step"].max()) + context + 2
    codes = stored["episode_id"] * span + stored["episode_step"]  # one sortable code per (episode, step)
    order = np.argsort(codes, kind="stable")
    codes, live = codes[order], live[order]
    asked = memory.get(np.asarray(keys, dtype=np.int64), fields=("episode_id", "episode_step"))
    centre = asked["episode_id"] * span + asked["episode_step"]
    low = np.searchsorted(codes, centre - np.minimum(asked["episode_step"], context), side="left")
    high = np.searchsorted(codes, centre + context, side="right")
    return {key: live[lo:hi].tolist() for key, lo, hi in zip(keys, low.tolist(), high.tolist())}


def _add_frame(frames: list[str], renderer: StateRenderer, state: np.ndarray | None, quality: int) -> int:
    if state is None or not np.isfinite(state).all() or state.size != renderer.nq + renderer.nv:
        return -1
    frames.append(image_data_uri(renderer.render(state), "jpeg", quality))
    return len(frames) - 1


def _rounded(values: Any, digits: int = 7) -> Any:
    """Floats with ``digits`` significant digits: 7, float32's precision; 5 for the observation plots."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim == 0:
        return float(f"{float(array):.{digits}g}")
    return [float(f"{v:.{digits}g}") for v in array.reshape(-1).tolist()]


def _step_data(step: int, episode: Episode, frame: int, forgotten: dict[int, dict[str, Any]], top: int,
               action_space: Any) -> dict[str, Any]:
    explanation = episode.explanations[step]
    combined = explanation.combines
    return {
        "reward": _rounded(episode.rewards[step]),
        "action": _rounded(explanation.action),
        "observation": _rounded(episode.observations[step], 5),
        "frame": frame,
        "random": explanation.random,
        "chosenRank": explanation.chosen_rank,
        "cards": _card_ranks(explanation, top),
        "keys": [row.key for row in explanation.evidence],
        "similarity": [_rounded(row.similarity) for row in explanation.evidence],
        "rule": explanation.rule,
        "weights": _rounded(explanation.weights) if not explanation.random else [],
        # how a combining rule formed the action, in scaled units ([-1, 1]) as the rule computes
        "weightedSum": _rounded(explanation.weighted_sum) if combined else None,
        "correction": _rounded(explanation.correction) if combined and explanation.correction is not None else None,
        "scaledAction": _rounded(explanation.scaled_action) if not explanation.random else None,
        "combination": "" if explanation.random else combination_html(explanation, action_space),
        "forget": {str(key): {**{name: value for name, value in answer.items() if name != "explanation"},
                              "action": _rounded(answer["action"]),
                              "q": None if answer["q"] is None else _rounded(answer["q"]),
                              "weight": None if answer["weight"] is None else _rounded(answer["weight"]),
                              "similarity": None if answer["similarity"] is None else _rounded(answer["similarity"])}
                   for key, answer in forgotten.items()},
    }


def _rows_data(keys: np.ndarray, columns: dict[str, np.ndarray], frames: dict[int, int], contexts: dict[int, list[int]]) -> dict[str, Any]:
    rows = {}
    for i, key in enumerate(keys.tolist()):
        rows[str(key)] = {
            "observation": _rounded(columns["observation"][i], 5),
            "action": _rounded(columns["action"][i]),
            "scaledAction": _rounded(columns["scaled_action"][i]),
            "reward": _rounded(columns["reward"][i]),
            "q": _rounded(columns["q"][i]),
            "episode": int(columns["episode_id"][i]),
            "step": int(columns["episode_step"][i]),
            "timestep": int(columns["timestep"][i]),
            "frame": frames.get(key, -1),
        }
        if key in contexts:
            rows[str(key)]["context"] = contexts[key]
    return rows


# ---------------------------------------------------------------------- the page
def _page(env_id: str, facts: dict[str, Any], data_json: str, frames_json: str) -> str:
    table = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in facts.items())
    safe = lambda text: text.replace("</", "<\\/")  # noqa: E731 - nothing in the JSON may close the script element
    template = pathlib.Path(__file__).with_name("viewer.html").read_text(encoding="utf-8")
    return (template.replace("__TITLE__", html.escape(env_id)).replace("__FACTS__", table)
            .replace("__RULE__", html.escape(str(facts["how actions are chosen"])))
            .replace("__DATA__", safe(data_json)).replace("__FRAMES__", safe(frames_json))
            .replace("__CHOSEN__", CHOSEN_COLOUR).replace("__OTHER__", OTHER_COLOUR))


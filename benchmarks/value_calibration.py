"""How well do a trained ANQ's stored q values predict what actually followed? (issue 8)

    python -m benchmarks.value_calibration logs/anq/Hopper-v4_1/Hopper-v4.zip

For every stored episode that is whole in memory (its first step kept) and ended by a termination,
the Monte-Carlo return ``G_t = sum_k gamma**k r_t+k`` of what followed each row is exact: no
bootstrap. The table compares the rows' q (after the last learning phase) with G, overall and by
how many steps before the termination the row was. q is the value of the stored action under the
neighbour-averaged backup of eq. (6)-(7), G that of the behaviour that was actually run, so they
need not agree; but q far above G right before a termination means the backup does not see the
fall coming, and the argmax over neighbours (eq. 9) then picks actions that lead to falls.
Truncated episodes (time limit) are left out: their return depends on a bootstrap.
"""

from __future__ import annotations

import argparse
from typing import NamedTuple

import numpy as np

from sb3_anq.memory import ANQMemory
from sb3_anq.memory import episode_returns


class Calibration(NamedTuple):
    n_rows: int  # live rows in memory
    n_episodes: int  # whole terminated episodes used
    episode_lengths: np.ndarray  # their lengths
    q: np.ndarray  # q of their rows
    returns: np.ndarray  # Monte-Carlo return of their rows
    steps_left: np.ndarray  # steps from the row to its episode's termination (0: the terminal row)


def calibration(memory: ANQMemory, gamma: float) -> Calibration:
    live = np.flatnonzero(memory.alive)
    if len(live) == 0:
        empty = np.zeros(0)
        return Calibration(0, 0, empty.astype(np.int64), empty, empty, empty.astype(np.int64))
    episodes, steps = memory.episode_ids[live], memory.episode_steps[live]  # episode ids are unique across envs
    returns = episode_returns(episodes, steps, memory.rewards[live], memory.terminated[live], gamma)
    order = np.lexsort((steps, episodes))
    sorted_episodes = episodes[order]
    starts = np.flatnonzero(np.r_[True, sorted_episodes[1:] != sorted_episodes[:-1]])
    lasts = np.r_[starts[1:], len(order)] - 1
    counts = lasts - starts + 1
    first_step, last_step = steps[order[starts]], steps[order[lasts]]
    # whole (first step kept, no gap) and ended by a termination: the return is exact
    used = (first_step == 0) & (last_step == counts - 1) & memory.terminated[live[order[lasts]]]
    rows = order[np.repeat(used, counts)]
    steps_left = np.repeat(last_step, counts)[np.repeat(used, counts)] - steps[rows]
    return Calibration(len(live), int(used.sum()), counts[used], memory.q_values[live[rows]].astype(np.float64),
                       returns[rows].astype(np.float64), steps_left)


def report(cal: Calibration, before: tuple[int, ...] = (0, 1, 2, 5, 10, 20, 50, 100)) -> str:
    if cal.n_episodes == 0:
        return f"{cal.n_rows} rows in memory, no whole terminated episode: nothing to compare."
    gap = cal.q - cal.returns
    corr = float(np.corrcoef(cal.q, cal.returns)[0, 1]) if len(cal.q) > 1 and cal.q.std() > 0 and cal.returns.std() > 0 else float("nan")
    lines = [
        f"{cal.n_rows} rows in memory; {cal.n_episodes} whole terminated episodes ({len(cal.q)} rows), "
        f"length mean {cal.episode_lengths.mean():.0f}, max {cal.episode_lengths.max()}",
        f"q mean {cal.q.mean():.1f}, Monte-Carlo return mean {cal.returns.mean():.1f}, "
        f"q - return mean {gap.mean():.1f}, correlation {corr:.3f}",
        "",
        "| steps before the termination | rows | q mean | q std | return mean | q - return |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for k in before:
        sel = cal.steps_left == k
        if sel.any():
            lines.append(f"| {k} | {sel.sum()} | {cal.q[sel].mean():.1f} | {cal.q[sel].std():.1f} | "
                         f"{cal.returns[sel].mean():.1f} | {gap[sel].mean():.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="an ANQ model file (saved with its memory)")
    args = parser.parse_args(argv)
    from sb3_anq import ANQ

    model = ANQ.load(args.model, device="cpu")
    print(report(calibration(model.replay_buffer, model.gamma)))


if __name__ == "__main__":
    main()

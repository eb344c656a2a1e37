"""benchmarks.value_calibration: q against the Monte-Carlo return of whole terminated episodes."""

import numpy as np
from gymnasium import spaces

from benchmarks.value_calibration import calibration, report
from sb3_anq.memory import ANQMemory

OBS = spaces.Box(-10, 10, (3,), np.float32)
ACT = spaces.Box(-1, 1, (2,), np.float32)


def append_episode(memory, rewards, terminated, truncated=False):
    n = len(rewards)
    keys = []
    for i, r in enumerate(rewards):
        last = i == n - 1
        keys.append(memory.append(np.full((1, 3), i), np.full((1, 3), i + 1), np.zeros((1, 2)), [r],
                                  [terminated and last], [truncated and last])[0])
    return np.array(keys)


def test_returns_and_steps_left_of_whole_terminated_episodes_only():
    memory = ANQMemory(20, OBS, ACT)
    head = append_episode(memory, [1.0, 1.0, 1.0, 1.0], terminated=True)  # its first row is trimmed below
    done = append_episode(memory, [1.0, 2.0, 4.0], terminated=True)
    append_episode(memory, [5.0, 5.0], terminated=False, truncated=True)  # time limit: left out
    memory.forget(head[:1])
    memory.update(done, np.array([10.0, 9.0, 4.0]))
    cal = calibration(memory, gamma=0.5)
    assert cal.n_episodes == 1 and cal.n_rows == 8
    np.testing.assert_allclose(cal.returns, [1 + 0.5 * 2 + 0.25 * 4, 2 + 0.5 * 4, 4])
    np.testing.assert_array_equal(cal.steps_left, [2, 1, 0])
    np.testing.assert_allclose(cal.q, [10.0, 9.0, 4.0])
    text = report(cal, before=(0, 1))
    assert "| 0 | 1 | 4.0 | 0.0 | 4.0 | 0.0 |" in text
    assert "| 1 | 1 | 9.0 | 0.0 | 4.0 | 5.0 |" in text


def test_no_terminated_episode_says_so():
    memory = ANQMemory(10, OBS, ACT)
    assert "0 rows in memory, no whole terminated episode" in report(calibration(memory, 0.99))
    append_episode(memory, [1.0, 1.0], terminated=False, truncated=True)
    assert "no whole terminated episode" in report(calibration(memory, 0.99))

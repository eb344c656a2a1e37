"""
Run one probe of issue 17 through the RL Zoo with the per-phase diagnostics:

    PROBE=none|A DIAG_CSV=diag.csv python -m benchmarks.probes.run --algo anq --env Hopper-v4 -n 200000 \
        --eval-freq 20000 --eval-episodes 5 --seed 0 -f logs

PROBE=A: benchmarks/probes/state_action.py, D: nstep.py, E: elite.py, R: raw_keys.py, RA: raw_keys.py + state_action.py (settings from A_*, D_*, E_* variables).
"""
import os
import sys

from benchmarks.probes import diagnostics

diagnostics.install(os.environ.get("DIAG_CSV", "diag.csv"))
probe = os.environ.get("PROBE", "none")
if probe == "A":
    from benchmarks.probes import state_action

    state_action.install()
elif probe == "D":
    from benchmarks.probes import nstep

    nstep.install()
elif probe == "E":
    from benchmarks.probes import elite

    elite.install()
elif probe == "R":
    from benchmarks.probes import raw_keys

    raw_keys.install()
elif probe == "RA":  # raw keys and A together
    from benchmarks.probes import raw_keys, state_action

    raw_keys.install()
    state_action.install()
elif probe != "none":
    raise SystemExit(f"unknown PROBE {probe!r}")

from rl_zoo3.train import train  # noqa: E402

sys.argv = ["train"] + sys.argv[1:]
train()

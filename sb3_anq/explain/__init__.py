"""Explanations of ANQ's actions (paper sections 4.2-4.3): evidence, plain-language answers, reports.

``write_report`` (matplotlib) and ``write_viewer`` (the interactive page) are imported on first use
so that importing the algorithm stays light.
"""

from typing import Any

from sb3_anq.explain.explanation import Evidence, Explanation, explain
from sb3_anq.explain.fidelity import FidelityResult, fidelity

__all__ = ["Evidence", "Explanation", "FidelityResult", "explain", "fidelity", "write_report", "write_viewer"]


def __getattr__(name: str) -> Any:
    if name == "write_report":
        from sb3_anq.explain.report import write_report

        return write_report
    if name == "write_viewer":
        from sb3_anq.explain.viewer import write_viewer

        return write_viewer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

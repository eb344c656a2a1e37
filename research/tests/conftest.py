"""research/tests reuse the product suite's helpers (tests/): its directory is importable from here."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "tests"))

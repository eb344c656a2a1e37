"""Small process-level helpers."""

from __future__ import annotations

import ctypes
from typing import Any

_MALLOC_TRIM: Any = None


def release_free_heap() -> None:
    """
    Hand the heap memory freed by a learning phase (its temporary arrays, the old index) back to
    the OS where glibc allows it: without it the resident size settles about 17% higher
    (605 against 517 MiB, Hopper, 100k rows, 1 thread). Does nothing elsewhere.
    """
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            _MALLOC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)

"""
Byte planes: an ``(n, ...)`` array stored as its bytes regrouped, byte k of every value of a column
together, so that the bytes that repeat (a float's sign and exponent, a small id's high bytes) deflate
well. The memory's codec (``sb3_anq.memory.codec``) stores its float columns so, the graph's codec
(``sb3_anq.memory.graph_codec``) its neighbour ids.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

#: Members of the memory's zip stored as they are, not deflated: the low bytes of floats, which do not deflate.
STORED_SUFFIX = "_low_bytes"


def to_planes(array: np.ndarray) -> np.ndarray:
    """
    The bytes of an ``(n, ...)`` array as ``(itemsize, columns, n)`` planes: byte k of every value of a
    column together. The high bytes of floats (sign, exponent) and of small ids repeat and deflate
    well; values in their native order deflate by a few percent only.
    """
    array = np.ascontiguousarray(array)
    columns = int(np.prod(array.shape[1:], dtype=np.int64))
    return np.ascontiguousarray(array.reshape(len(array), columns, 1).view(np.uint8).transpose(2, 1, 0))


def float_planes(name: str, array: np.ndarray) -> Iterator[tuple[str, np.ndarray]]:
    """
    A float32 column as byte planes in two arrays: the high byte (sign, exponent, the top mantissa
    bit), which deflates to a fraction, and the three low bytes, which do not and are stored as they
    are (``STORED_SUFFIX``): deflating them would cost most of the save's deflate time for 2%.
    """
    planes = to_planes(array)
    yield f"{name}_high_bytes", planes[-1:]
    yield f"{name}{STORED_SUFFIX}", planes[:-1]


def float_column(arrays: dict[str, np.ndarray], name: str, shape: tuple[int, ...]) -> np.ndarray:
    """The ``(n, *shape)`` float32 column ``float_planes`` stored as ``name``."""
    return from_planes(np.concatenate([arrays[f"{name}{STORED_SUFFIX}"], arrays[f"{name}_high_bytes"]]), shape)


def from_planes(planes: np.ndarray, shape: tuple[int, ...], dtype: Any = np.float32) -> np.ndarray:
    """The ``(n, *shape)`` array ``to_planes`` gave ``planes`` from."""
    planes = np.asarray(planes, dtype=np.uint8)
    if planes.ndim != 3 or planes.shape[0] != np.dtype(dtype).itemsize:
        raise ValueError(f"saved memory is inconsistent: byte planes of shape {planes.shape}.")
    return np.ascontiguousarray(planes.transpose(2, 1, 0)).view(dtype).reshape(planes.shape[2], *shape)

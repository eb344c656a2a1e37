"""
The HNSW graph of ``HNSWIndex.graph()`` in three streams, for the model file (docs/file-format.md,
"The HNSW graph: stored in three streams"): the kind of each neighbour slot, the ids stored as
distances from their node, and the ranks of the links that go both ways. Vectorised numpy: no loop
over nodes.
"""

from __future__ import annotations

import numpy as np

from sb3_anq.memory.index import HNSWIndex
from sb3_anq.memory.planes import from_planes, to_planes


def encode_graph(index: HNSWIndex) -> dict[str, np.ndarray]:
    graph = index.graph()
    arrays = {"index_levels": graph["levels"], "index_list_lengths": np.diff(graph["offsets"]).astype(np.int32),
              "index_entry": graph["entry"], "index_build": graph["build"]}
    arrays.update({f"index_neighbor_{name}": stream for name, stream in encode_neighbors(graph["neighbors"], graph["offsets"]).items()})
    return arrays


def encode_neighbors(neighbors: np.ndarray, offsets: np.ndarray) -> dict[str, np.ndarray]:
    """
    The graph's neighbour lists (node ``i``'s at ``offsets[i]:offsets[i+1]``, ``-1`` where not full)
    in three streams, in list order (the search visits a list in its order). Each slot has a kind
    (2 bits): 0 ``-1``; 1 an id ``e >= i``, stored as ``e - i``; 2 an id ``e < i``, stored as
    ``i - e - 1``; 3 an id ``e < i`` whose own list holds ``i`` (most links go both ways), stored as
    its rank among the kind-1 links into ``i``: a few bits where an id takes 19 at 500k nodes.
    """
    owner = _owners(offsets)
    delta = neighbors - owner
    up, down = delta >= 0, (neighbors >= 0) & (delta < 0)
    keys, starts = _links_up(neighbors, owner, up, len(offsets) - 1)
    kinds = up.view(np.uint8) | (down.view(np.uint8) << 1)
    down = np.flatnonzero(down)
    wanted = owner[down].astype(np.int64) * len(starts) + neighbors[down]  # the link e -> i making i -> e two-way
    positions = np.searchsorted(keys, wanted)
    two_way = keys[np.minimum(positions, len(keys) - 1)] == wanted if len(keys) else np.zeros(len(down), dtype=bool)
    kinds[down[two_way]] = 3
    ids = np.where(up, delta, ~delta)[(kinds == 1) | (kinds == 2)]  # ~delta = i - e - 1
    ranks = positions[two_way] - starts[owner[down[two_way]]]
    packed = np.zeros(-(-len(kinds) // 4) * 4, dtype=np.uint8)
    packed[: len(kinds)] = kinds
    packed = packed.reshape(-1, 4) << np.array([0, 2, 4, 6], dtype=np.uint8)
    return {"ids": to_planes(ids.astype(np.uint32)), "kinds": np.bitwise_or.reduce(packed, axis=1),
            "ranks": ranks.astype(np.min_scalar_type(ranks.max(initial=0)))}


def decode_neighbors(streams: dict[str, np.ndarray], offsets: np.ndarray) -> np.ndarray:
    n_slots = int(offsets[-1])
    packed = np.asarray(streams["kinds"], dtype=np.uint8)
    kinds = ((packed[:, None] >> np.array([0, 2, 4, 6], dtype=np.uint8)) & 3).reshape(-1)[:n_slots]
    ids, ranks = from_planes(streams["ids"], (), np.int32), np.asarray(streams["ranks"], dtype=np.int64)
    counts = np.bincount(kinds, minlength=4)
    if len(kinds) != n_slots or len(ids) != counts[1] + counts[2] or len(ranks) != counts[3]:
        raise ValueError(f"saved memory is inconsistent: its graph's neighbour lists do not fit {n_slots} slots.")
    owner = _owners(offsets)
    neighbors = np.full(n_slots, -1, dtype=np.int32)
    stored = (kinds == 1) | (kinds == 2)
    neighbors[stored] = owner[stored] + np.where(kinds[stored] == 1, ids, ~ids)
    keys, starts = _links_up(neighbors, owner, kinds == 1, len(offsets) - 1)
    two_way = np.flatnonzero(kinds == 3)
    positions = starts[owner[two_way]] + ranks
    if len(two_way) and positions.max() >= len(keys):
        raise ValueError("saved memory is inconsistent: its graph refers to links it does not hold.")
    neighbors[two_way] = keys[positions] % len(starts)
    return neighbors


def _owners(offsets: np.ndarray) -> np.ndarray:
    """The node whose list each slot is in."""
    return np.repeat(np.arange(len(offsets) - 1, dtype=np.int32), np.diff(offsets).astype(np.int64))


def _links_up(neighbors: np.ndarray, owner: np.ndarray, up: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """
    The sorted keys ``e * n + i`` of the links ``i -> e`` of the slots ``up`` (with repeats: a node
    may list a neighbour at two levels), and where the links into each node start among them.
    """
    keys = np.sort(neighbors[up].astype(np.int64) * n + owner[up])
    return keys, np.searchsorted(keys, np.arange(n, dtype=np.int64) * n)

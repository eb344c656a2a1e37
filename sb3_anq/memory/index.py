"""The memory's search index (paper section 3.2, INDEX and SEARCH).

``HNSWIndex``: a FAISS HNSW graph over unit-norm embeddings in FAISS's idiom: built once over an
``(n, d)`` float32 array, ``add`` more vectors, ``search`` (descending the graph from the top) or
``search_from`` (starting at given nodes of the bottom level), ``serialize`` / ``deserialize``. Ids
are positions in the order vectors were added.

``RowIndex``: that graph over the memory rows of one ``index()`` (id i is row ``keys[i]``), and which
of them are still live. Rows leave the memory between two builds in two ways: overwritten at
capacity (always the oldest, so an id is overwritten iff it lies below ``first_live_id``: masked from
the results) and dropped (``trim``, ``forget``: anywhere, excluded during the search itself by FAISS's
ID selector, so that a search still finds k live rows without a rebuild of the graph).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import faiss
import numpy as np
from faiss import swig_ptr

#: The HNSW settings a memory takes, ``[low, high]``: FAISS's graph of degree M = 1 crashes its build;
#: above these a search allocates efSearch candidates, a graph M links a node, for no gain.
HNSW_LIMITS = {"hnsw_m": (2, 1024), "ef_search": (1, 2**16), "ef_construction": (1, 2**16)}


def check_hnsw_settings(hnsw_m: int, ef_search: int, ef_construction: int) -> None:
    """A ``ValueError`` naming the first of the HNSW settings outside ``HNSW_LIMITS``."""
    for name, value in (("hnsw_m", hnsw_m), ("ef_search", ef_search), ("ef_construction", ef_construction)):
        low, high = HNSW_LIMITS[name]
        if not low <= int(value) <= high:
            raise ValueError(f"{name} must lie in [{low}, {high}], got {value}.")


#: Searches of fewer queries than this (acting's, one query an env) run on one OpenMP thread. FAISS
#: parallelises a search over its queries, so a few gain nothing from more threads, and on a machine
#: whose cores are busy every step's parallel region waits at its barrier for threads that wait
#: for a core (benchmarks/threads.py measures a run beside busy processes). One thread or several,
#: a search returns the same neighbours: each query is searched on one thread either way.
SERIAL_SEARCH_BELOW = 32


@contextlib.contextmanager
def _one_thread_if_few(n_queries: int) -> Iterator[None]:
    """Run the block on one OpenMP thread when it searches fewer than ``SERIAL_SEARCH_BELOW`` queries."""
    threads = faiss.omp_get_max_threads() if n_queries < SERIAL_SEARCH_BELOW else 1
    if threads == 1:
        yield
        return
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(threads)


class HNSWIndex:
    """
    ``faiss.IndexHNSWFlat`` with the inner product as similarity (cosine on unit-norm vectors).

    :param dim: vector width
    :param m: graph degree M (paper: 16)
    :param ef_search: candidates kept during a search (paper "ef": 10)
    :param ef_construction: candidates kept while inserting (FAISS's default is 40)
    """

    def __init__(self, dim: int, m: int, ef_search: int, ef_construction: int, faiss_index: faiss.IndexHNSW | None = None):
        if faiss_index is None:
            faiss_index = faiss.IndexHNSWFlat(int(dim), int(m), faiss.METRIC_INNER_PRODUCT)
            faiss_index.hnsw.efConstruction = int(ef_construction)
        faiss_index.hnsw.efSearch = int(ef_search)
        self.ef_search = int(ef_search)
        self.faiss_index = faiss_index
        # The bound method, looked up once: attribute access on SWIG objects costs microseconds.
        self._search_c = faiss_index.search_c

    @property
    def ntotal(self) -> int:
        return int(self.faiss_index.ntotal)

    def add(self, vectors: np.ndarray) -> None:
        """Insert ``(n, d)`` vectors into the graph; they get the ids ``ntotal .. ntotal + n - 1``."""
        self.faiss_index.add(np.ascontiguousarray(vectors, dtype=np.float32))

    def search(self, queries: np.ndarray, k: int, params: faiss.SearchParametersHNSW | None = None) -> tuple[np.ndarray, np.ndarray]:
        """
        ``(similarities, ids)``, both ``(n, k)``, best first; id ``-1`` where fewer were found.
        ``queries`` must be a C-contiguous float32 ``(n, d)`` array (not copied: the per-step path).
        ``params``: FAISS's search-time settings (their ``efSearch`` and ID selector) instead of the index's.
        """
        if k > self.ef_search and params is None:
            with self._candidates_for(k):
                return self.search(queries, k)
        n = len(queries)
        sims = np.empty((n, k), dtype=np.float32)
        ids = np.empty((n, k), dtype=np.int64)
        # search_c with preallocated outputs: skips the wrapper's checks and allocations.
        with _one_thread_if_few(n):
            if params is None:
                self._search_c(n, swig_ptr(queries), k, swig_ptr(sims), swig_ptr(ids))
            else:
                self._search_c(n, swig_ptr(queries), k, swig_ptr(sims), swig_ptr(ids), params)
        return sims, ids

    def search_from(
        self, queries: np.ndarray, entry_ids: np.ndarray, entry_vectors: np.ndarray, k: int,
        params: faiss.SearchParametersHNSW | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Like ``search``, but each query's search starts at its node ``entry_ids[i]`` of the graph's
        bottom level (whose vector is ``entry_vectors[i]``) instead of descending from the top:
        when the entry lies close to the query, most of the search's work is saved.
        """
        n = len(queries)
        sims = np.empty((n, k), dtype=np.float32)
        ids = np.empty((n, k), dtype=np.int64)
        entry_ids = np.ascontiguousarray(entry_ids, dtype=np.int32)  # locals: swig_ptr holds no reference
        # FAISS's HNSW keeps similarities (not negated distances) for inner-product indexes.
        entry_sims = np.ascontiguousarray(np.einsum("ij,ij->i", queries, entry_vectors), dtype=np.float32)
        with self._candidates_for(k), _one_thread_if_few(n):
            self.faiss_index.search_level_0(
                n, swig_ptr(queries), k, swig_ptr(entry_ids), swig_ptr(entry_sims), swig_ptr(sims), swig_ptr(ids), 1, 1, params
            )
        return sims, ids

    @contextlib.contextmanager
    def _candidates_for(self, k: int) -> Iterator[None]:
        """
        HNSW keeps ``efSearch`` candidates, so it finds at most that many neighbours: a search for
        more raises efSearch to k for that call (FAISS's advice: efSearch >= k).
        """
        if k <= self.ef_search:
            yield
            return
        ef_search, self.ef_search = self.ef_search, int(k)
        self.faiss_index.hnsw.efSearch = int(k)
        try:
            yield
        finally:
            self.ef_search = ef_search
            self.faiss_index.hnsw.efSearch = ef_search

    def vectors(self) -> np.ndarray:
        """The ``(ntotal, d)`` vectors the graph was built over, in id order (a copy)."""
        storage = faiss.downcast_index(self.faiss_index.storage)
        return faiss.vector_to_array(storage.codes).view(np.float32).reshape(self.ntotal, self.faiss_index.d)

    def graph(self) -> dict[str, np.ndarray]:
        """
        The graph as arrays: each node's top level + 1 (``levels``), its neighbour lists level by
        level, ``-1``-padded (``neighbors``, ``offsets[i]:offsets[i+1]`` for node i), the entry point
        and the build's settings. ``from_graph`` with ``vectors()`` gives the index again, every byte.
        """
        hnsw = self.faiss_index.hnsw
        return {
            "levels": faiss.vector_to_array(hnsw.levels),
            "offsets": faiss.vector_to_array(hnsw.offsets),
            "neighbors": faiss.vector_to_array(hnsw.neighbors),
            "entry": np.array([hnsw.entry_point, hnsw.max_level], dtype=np.int64),
            "build": np.array([hnsw.nb_neighbors(1), hnsw.efConstruction], dtype=np.int64),
        }

    @classmethod
    def from_graph(cls, vectors: np.ndarray, graph: dict[str, np.ndarray], ef_search: int) -> HNSWIndex:
        """
        The index ``graph()`` describes, over ``vectors`` (``(n, d)``, in id order), without a build.
        The graph is checked first (``check_graph``): FAISS trusts every value and crashes on one
        out of range.
        """
        check_graph(graph, len(vectors))
        m, ef_construction = (int(x) for x in graph["build"])
        index = cls(vectors.shape[1], m, ef_search, ef_construction)
        hnsw = index.faiss_index.hnsw
        for name in ("levels", "offsets", "neighbors"):
            faiss.copy_array_to_vector(np.ascontiguousarray(graph[name]), getattr(hnsw, name))
        hnsw.entry_point, hnsw.max_level = (int(x) for x in graph["entry"])
        index.faiss_index.storage.add(np.ascontiguousarray(vectors, dtype=np.float32))
        index.faiss_index.ntotal = len(vectors)
        return index

    def serialize(self) -> np.ndarray:
        return faiss.serialize_index(self.faiss_index)

    @classmethod
    def deserialize(cls, data: np.ndarray, ef_search: int) -> HNSWIndex:
        # deserialize_index already returns the concrete class; wrapping it again with downcast_index
        # would leave the only owning Python object to be collected, and the index with it.
        faiss_index = faiss.deserialize_index(np.asarray(data, dtype=np.uint8))
        if not isinstance(faiss_index, faiss.IndexHNSW):
            raise ValueError(f"the saved index is a {type(faiss_index).__name__}, not an HNSW index.")
        return cls(faiss_index.d, 0, ef_search, 0, faiss_index=faiss_index)

    def __getstate__(self) -> dict[str, Any]:
        # A SWIG object: pickle (SB3's save_replay_buffer, deepcopy) carries the index serialised.
        return {"serialized": self.serialize(), "ef_search": self.ef_search}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(HNSWIndex.deserialize(state["serialized"], state["ef_search"]).__dict__)


def list_lengths(m: int, levels: np.ndarray) -> np.ndarray:
    """
    The length of each node's neighbour list in FAISS's HNSW of degree ``m`` (2m slots at the bottom
    level, m at each level above), for nodes of ``levels`` (top level + 1); a ``ValueError`` where a
    level is one FAISS's graph of that degree does not have.
    """
    hnsw = faiss.HNSW(int(m))  # held: its vector is read in place
    cumulative = faiss.vector_to_array(hnsw.cum_nneighbor_per_level).astype(np.int64)
    levels = np.asarray(levels, dtype=np.int64)
    if len(levels) and (levels.min() < 1 or levels.max() >= len(cumulative)):
        bad = levels[(levels < 1) | (levels >= len(cumulative))][0]
        raise ValueError(f"its graph has a node of {bad} levels, where a graph of degree M={m} has 1 to {len(cumulative) - 1}")
    return cumulative[levels]


def check_graph(graph: dict[str, np.ndarray], n_nodes: int) -> None:
    """
    That ``graph`` (``HNSWIndex.graph()``'s arrays; ``neighbors`` may be left out) is an HNSW graph
    over ``n_nodes`` vectors that FAISS can search: a degree M it supports, a level for each node, each
    node's neighbour list as long as its levels make it, neighbour ids ``-1`` or in ``[0, n_nodes)``,
    the entry point a node of the top level. A ``ValueError`` names the value that is not.
    """
    m, ef_construction = (int(x) for x in graph["build"])
    for name, value in (("hnsw_m", m), ("ef_construction", ef_construction)):
        low, high = HNSW_LIMITS[name]
        if not low <= value <= high:
            raise ValueError(f"its graph was built with {name}={value}, outside [{low}, {high}]")
    levels = np.asarray(graph["levels"], dtype=np.int64)
    if levels.shape != (n_nodes,):
        raise ValueError(f"its graph has levels for {len(levels)} nodes, where it has {n_nodes} vectors")
    offsets = np.asarray(graph["offsets"], dtype=np.int64)
    if not np.array_equal(offsets, np.concatenate([[0], np.cumsum(list_lengths(m, levels))])):
        raise ValueError(f"its graph's neighbour lists are not as long as their nodes' levels make them (M={m})")
    entry_point, max_level = (int(x) for x in graph["entry"])
    if n_nodes == 0:
        if (entry_point, max_level) != (-1, -1):
            raise ValueError(f"its empty graph has the entry point {entry_point} at level {max_level}, where it has none")
    elif not 0 <= entry_point < n_nodes:
        raise ValueError(f"its graph's entry point {entry_point} is not one of its {n_nodes} nodes")
    elif max_level != levels.max() - 1 or levels[entry_point] != levels.max():
        raise ValueError(f"its graph's top level {max_level} and entry point {entry_point} (of level "
                         f"{levels[entry_point] - 1}) are not the top level of its nodes ({levels.max() - 1})")
    if "neighbors" in graph:
        neighbors = np.asarray(graph["neighbors"])
        if neighbors.shape != (int(offsets[-1]),):
            raise ValueError(f"its graph has {neighbors.size} neighbour slots, where its lists make {int(offsets[-1])}")
        if len(neighbors) and (neighbors.min() < -1 or neighbors.max() >= n_nodes):
            bad = neighbors[(neighbors < -1) | (neighbors >= n_nodes)][0]
            raise ValueError(f"its graph has a neighbour id {bad}, not one of its {n_nodes} nodes")


def sorted_positions(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """
    ``np.searchsorted(sorted_keys, keys)`` for keys that occur in ``sorted_keys`` (unique, ascending):
    plain arithmetic when ``sorted_keys`` is a run of consecutive integers (the usual case: no row
    forgotten), which costs 1/20 of the binary search for the millions of neighbour keys of a phase.
    """
    keys = np.asarray(keys, dtype=np.int64)
    n = len(sorted_keys)
    if n and int(sorted_keys[-1]) - int(sorted_keys[0]) + 1 == n:
        return keys - int(sorted_keys[0])
    return np.searchsorted(sorted_keys, keys)


class RowIndex:
    """
    An ``HNSWIndex`` over memory rows: id i is the row of key ``keys[i]`` (sorted, oldest first).

    :param hnsw: the graph (None: nothing to search)
    :param keys: the key of each id
    :param kept: per id, False where the row was dropped (trim, forget) since the graph was built;
        None when none was (then a search runs as FAISS's plain search, the per-step path)
    """

    def __init__(self, hnsw: HNSWIndex | None = None, keys: np.ndarray | None = None, kept: np.ndarray | None = None):
        self.hnsw = hnsw
        self.keys = np.zeros(0, dtype=np.int64) if keys is None else np.asarray(keys, dtype=np.int64)
        if hnsw is not None and hnsw.ntotal != len(self.keys):
            raise ValueError(f"saved memory is inconsistent: its index holds {hnsw.ntotal} rows but {len(self.keys)} index keys.")
        self.searchable = hnsw is not None and hnsw.ntotal > 0  # kept: SWIG attribute reads cost microseconds
        n_keys = len(self.keys)
        self.first_key = int(self.keys[0]) if n_keys else 0
        self.contiguous = n_keys == 0 or int(self.keys[-1]) - self.first_key + 1 == n_keys
        self.kept = None if kept is None or kept.all() else np.asarray(kept, dtype=bool)
        self._selector: tuple[Any, ...] | None = None  # FAISS objects of the search-time exclusion, built on use

    def drop(self, keys: np.ndarray) -> None:
        """Exclude the rows ``keys`` (sorted, unique; those not indexed are ignored) from every later search."""
        if not len(self.keys):
            return
        ids = np.searchsorted(self.keys, keys)
        ids = ids[(ids < len(self.keys)) & (self.keys[np.minimum(ids, len(self.keys) - 1)] == keys)]
        if not len(ids):
            return
        if self.kept is None:
            self.kept = np.ones(len(self.keys), dtype=bool)
        self.kept[ids] = False
        self._selector = None

    def first_live_id(self, oldest_key: int) -> int:
        """Position in ``keys`` of the first key at least ``oldest_key`` (the rows below were overwritten)."""
        if oldest_key <= self.first_key:
            return 0
        if self.contiguous:
            return oldest_key - self.first_key
        return int(np.searchsorted(self.keys, oldest_key))

    def search(self, queries: np.ndarray, k: int, oldest_key: int) -> tuple[np.ndarray, np.ndarray]:
        """
        ``(keys, similarities)``, both ``(n, k)``, of the ``k`` nearest live rows of each query, best
        first; ``-1`` / ``-inf`` where fewer were found (or the rows were overwritten, keys below
        ``oldest_key``, since the graph was built).
        """
        assert self.hnsw is not None
        if self.kept is None:
            sims, ids = self.hnsw.search(queries, k)
        else:
            sims, ids = self.hnsw.search(queries, k, self._search_parameters(k))
        return self._search_again_where_none_is_live(queries, k, oldest_key, *self._live_results(sims, ids, oldest_key))

    def search_from(
        self, queries: np.ndarray, entry_keys: np.ndarray, k: int, oldest_key: int, vectors_of: Callable[[np.ndarray], np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        ``search`` where the search of query i starts at the node of row ``entry_keys[i]`` (indexed;
        ``vectors_of(keys)`` gives their vectors), from the top where ``entry_keys[i]`` is -1.
        """
        assert self.hnsw is not None
        params = None if self.kept is None else self._search_parameters(k)
        sims = np.empty((len(queries), k), dtype=np.float32)
        ids = np.empty((len(queries), k), dtype=np.int64)
        given = entry_keys >= 0
        if not given.all():
            sims[~given], ids[~given] = self.hnsw.search(np.ascontiguousarray(queries[~given]), k, params)
        if given.any():
            entry_keys = entry_keys[given]
            entries = sorted_positions(self.keys, entry_keys)
            inside = (entries >= 0) & (entries < len(self.keys))
            if not (inside.all() and (self.keys[np.where(inside, entries, 0)] == entry_keys).all()):
                raise KeyError("entry_keys must be rows of the index (indexed at the last index()).")
            sims[given], ids[given] = self.hnsw.search_from(np.ascontiguousarray(queries[given]), entries, vectors_of(entry_keys), k, params)
        return self._search_again_where_none_is_live(queries, k, oldest_key, *self._live_results(sims, ids, oldest_key))

    def _search_again_where_none_is_live(self, queries: np.ndarray, k: int, oldest_key: int, keys: np.ndarray,
                                         sims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        ``(keys, sims)``, with the queries whose every neighbour found was overwritten since the build
        (the ring turned over past them) searched again among the live rows only: so that a search
        finds live rows whenever the index holds some, and a choice made from them depends on the
        query and the memory alone. Rare, and slower than the plain search (FAISS's ID selector).
        """
        first_live = self.first_live_id(oldest_key)
        if first_live == 0 or first_live >= len(self.keys):  # none overwritten, or all
            return keys, sims
        lost = keys.max(axis=1) < 0
        if not lost.any():
            return keys, sims
        assert self.hnsw is not None
        live_ids = faiss.IDSelectorRange(first_live, len(self.keys))
        selector = live_ids
        if self.kept is not None:
            bits = np.packbits(self.kept, bitorder="little")
            kept = faiss.IDSelectorBitmap(len(self.kept), swig_ptr(bits))
            selector = faiss.IDSelectorAnd(live_ids, kept)
        params = faiss.SearchParametersHNSW(sel=selector)
        params.efSearch = max(self.hnsw.ef_search, int(k))
        again_sims, again_ids = self.hnsw.search(np.ascontiguousarray(queries[lost]), k, params)
        found = again_ids >= 0
        keys[lost] = np.where(found, self.keys[again_ids], -1)
        sims[lost] = np.where(found, again_sims, -np.inf)
        return keys, sims

    def _live_results(self, sims: np.ndarray, ids: np.ndarray, oldest_key: int) -> tuple[np.ndarray, np.ndarray]:
        keys = self.keys[ids]  # ids of -1 pick the last key here; masked just below
        # Rows overwritten since the build are the oldest ones, and keys is sorted: an id is live iff
        # it is at least first_live_id (which also rules out FAISS's -1 for "not found"); dropped rows
        # were never returned.
        first_live = self.first_live_id(oldest_key)
        lowest = min(ids[0].tolist()) if len(ids) == 1 else int(ids.min())  # tolist: cheaper for one row
        if lowest >= first_live:
            return keys, sims
        live = ids >= first_live
        keys[~live] = -1
        sims[~live] = -np.inf
        return keys, sims

    def _search_parameters(self, k: int) -> faiss.SearchParametersHNSW:
        """FAISS's search-time settings that leave out the dropped rows (``kept``), with efSearch >= k."""
        assert self.hnsw is not None and self.kept is not None
        if self._selector is None:
            bits = np.packbits(self.kept, bitorder="little")  # IDSelectorBitmap: bit i & 7 of byte i >> 3
            selector = faiss.IDSelectorBitmap(len(self.kept), swig_ptr(bits))
            self._selector = (bits, selector, faiss.SearchParametersHNSW(sel=selector))  # bits: the selector holds no reference
        params = self._selector[2]
        params.efSearch = max(self.hnsw.ef_search, int(k))
        return params

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_selector": None}  # SWIG objects: built again on use

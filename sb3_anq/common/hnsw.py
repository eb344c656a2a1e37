"""The memory's search index: a FAISS HNSW graph over unit-norm embeddings (paper section 3.2).

A small class in FAISS's idiom: built once over an ``(n, d)`` float32 array, ``add`` more vectors,
``search`` (descending the graph from the top) or ``search_from`` (starting at given nodes of the
bottom level), ``serialize`` / ``deserialize``. Ids are positions in the order vectors were added;
which memory row an id is, is the memory's business.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import faiss
import numpy as np
from faiss import swig_ptr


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

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """
        ``(similarities, ids)``, both ``(n, k)``, best first; id ``-1`` where fewer were found.
        ``queries`` must be a C-contiguous float32 ``(n, d)`` array (not copied: the per-step path).
        """
        if k > self.ef_search:
            with self._candidates_for(k):
                return self.search(queries, k)
        n = len(queries)
        sims = np.empty((n, k), dtype=np.float32)
        ids = np.empty((n, k), dtype=np.int64)
        # search_c with preallocated outputs: skips the wrapper's checks and allocations.
        self._search_c(n, swig_ptr(queries), k, swig_ptr(sims), swig_ptr(ids))
        return sims, ids

    def search_from(self, queries: np.ndarray, entry_ids: np.ndarray, entry_vectors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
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
        with self._candidates_for(k):
            self.faiss_index.search_level_0(
                n, swig_ptr(queries), k, swig_ptr(entry_ids), swig_ptr(entry_sims), swig_ptr(sims), swig_ptr(ids)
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
        """The index ``graph()`` describes, over ``vectors`` (``(n, d)``, in id order), without a build."""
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

"""Exact inner-product search over memory-entry embeddings.

FAISS `IndexFlatIP` is exact, but it does not promise an order among equal similarities, and a
memory often holds entries with identical descriptions. `MemoryIndex.search` therefore orders by
(-similarity, insertion index) and, when ties straddle the k-th place, widens the FAISS query
until the tie group is complete, so the same query always returns the same ids in the same order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from schema.errors import UsageError
from schema.records import EncoderInfo
from town_core.encoders import TextEncoder

# How far a row's L2 norm may stray from 1 and still count as normalised (float32 rounding of
# a unit vector stays well inside this; an unnormalised vector does not).
NORM_TOLERANCE = 1e-3


class MemoryIndexError(UsageError):
    """Vectors or a query that do not fit the index: wrong shape, dimension, ids, or norm."""

    def __init__(self, where: str, problem: str) -> None:
        self.where, self.problem = where, problem
        super().__init__(f"memory index: {where}: {problem}")


def _check_unit_rows(matrix: npt.NDArray[np.float32], where: str, names: Sequence[str]) -> None:
    if not np.isfinite(matrix).all():
        row = int(np.flatnonzero(~np.isfinite(matrix).all(axis=1))[0])
        raise MemoryIndexError(f"{where} '{names[row]}'", "non-finite value")
    norms = np.linalg.norm(matrix.astype(np.float64), axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > NORM_TOLERANCE)
    if bad.size:
        row = int(bad[0])
        raise MemoryIndexError(f"{where} '{names[row]}'", f"L2 norm {norms[row]:.6g}, expected 1")


class MemoryIndex:
    """Memory-entry ids with their unit-length embeddings, searchable by inner product."""

    def __init__(
        self, ids: Sequence[str], vectors: npt.NDArray[np.float32], encoder: EncoderInfo | None = None
    ) -> None:
        """Index `vectors[i]` under `ids[i]`; `encoder`, if given, records (and checks) who embedded them."""
        if not isinstance(vectors, np.ndarray) or vectors.ndim != 2:
            shape = getattr(vectors, "shape", type(vectors).__name__)
            raise MemoryIndexError("vectors", f"expected an (n, dim) array, got {shape}")
        if vectors.dtype != np.float32:
            raise MemoryIndexError("vectors", f"expected dtype float32, got {vectors.dtype}")
        n, dim = vectors.shape
        if dim == 0:
            raise MemoryIndexError("vectors", "dimension is 0")
        if len(ids) != n:
            raise MemoryIndexError("ids", f"{len(ids)} ids for {n} vectors")
        seen: set[str] = set()
        for entry in ids:
            if entry in seen:
                raise MemoryIndexError("ids", f"duplicate id '{entry}'")
            seen.add(entry)
        if encoder is not None and encoder.dim != dim:
            raise MemoryIndexError(
                "vectors", f"dimension {dim}, but encoder '{encoder.encoder_id}' has {encoder.dim}"
            )
        matrix = np.ascontiguousarray(vectors)
        _check_unit_rows(matrix, "vector of entry", list(ids))
        self._ids = tuple(ids)
        self._dim = int(dim)
        self._encoder = encoder
        import faiss  # deferred: importing town_core should not pay for FAISS

        self._faiss = faiss.IndexFlatIP(self._dim)
        if n:
            self._faiss.add(matrix)

    @classmethod
    def from_texts(cls, encoder: TextEncoder, ids: Sequence[str], texts: Sequence[str]) -> MemoryIndex:
        """Embed `texts[i]` with `encoder` and index it under `ids[i]`, recording `encoder.info`."""
        if len(ids) != len(texts):
            raise MemoryIndexError("ids", f"{len(ids)} ids for {len(texts)} texts")
        return cls(ids, encoder.encode(texts), encoder=encoder.info)

    @property
    def ids(self) -> tuple[str, ...]:
        """Entry ids in insertion order."""
        return self._ids

    @property
    def dim(self) -> int:
        """Embedding dimension."""
        return self._dim

    @property
    def encoder(self) -> EncoderInfo | None:
        """The encoder that embedded the entries, if the builder said."""
        return self._encoder

    def __len__(self) -> int:
        """Number of indexed entries."""
        return len(self._ids)

    def search(self, query_vec: npt.NDArray[np.floating], k: int) -> list[tuple[str, float]]:
        """The min(k, n) entries most similar to `query_vec`, as (id, inner product).

        Ordered by descending similarity, ties broken by insertion index. `query_vec` has shape
        (dim,) or (1, dim) and unit length.
        """
        if k < 1:
            raise MemoryIndexError("k", f"expected k >= 1, got {k}")
        query = np.asarray(query_vec)
        if query.ndim == 2 and query.shape[0] == 1:
            query = query[0]
        if query.ndim != 1 or query.shape[0] != self._dim:
            raise MemoryIndexError("query", f"expected shape ({self._dim},), got {tuple(query.shape)}")
        if not np.issubdtype(query.dtype, np.floating):
            raise MemoryIndexError("query", f"expected a float vector, got dtype {query.dtype}")
        row = np.ascontiguousarray(query, dtype=np.float32).reshape(1, self._dim)
        _check_unit_rows(row, "query", ["query"])
        n = len(self._ids)
        if n == 0:
            return []
        k = min(k, n)
        fetch = k
        while True:
            sims, idxs = self._faiss.search(row, fetch)
            sims, idxs = sims[0], idxs[0]
            # Any entry not returned scores <= sims[-1]; if that is below the k-th score, no tie is cut off.
            if fetch == n or sims[fetch - 1] < sims[k - 1]:
                break
            fetch = min(n, 2 * fetch)
        order = sorted(zip(sims.tolist(), idxs.tolist(), strict=True), key=lambda pair: (-pair[0], pair[1]))
        return [(self._ids[idx], float(sim)) for sim, idx in order[:k]]

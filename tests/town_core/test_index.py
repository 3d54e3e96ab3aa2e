"""MemoryIndex: exact top-k by inner product, deterministic ties, shape checks."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import pytest

from schema.errors import UsageError
from schema.records import EncoderInfo
from town_core.encoders import MiniLMEncoder
from town_core.index import MemoryIndex, MemoryIndexError

DIM = 8


def _unit(rows: npt.ArrayLike) -> npt.NDArray[np.float32]:
    matrix = np.asarray(rows, dtype=np.float64)
    unit: npt.NDArray[np.float32] = (matrix / np.linalg.norm(matrix, axis=-1, keepdims=True)).astype(
        np.float32
    )
    return unit


def _random_unit(n: int, seed: int) -> npt.NDArray[np.float32]:
    return _unit(np.random.default_rng(seed).standard_normal((n, DIM)))


def _ids(n: int) -> list[str]:
    return [f"e{i}" for i in range(n)]


def test_top_k_is_the_exact_inner_product_order() -> None:
    vectors = _random_unit(40, seed=1)
    query = _random_unit(1, seed=2)[0]
    index = MemoryIndex(_ids(40), vectors)
    hits = index.search(query, 5)
    sims = vectors.astype(np.float64) @ query.astype(np.float64)
    assert [entry for entry, _ in hits] == [f"e{i}" for i in np.argsort(-sims)[:5]]
    for entry, sim in hits:
        assert sim == pytest.approx(sims[int(entry[1:])], abs=1e-6)
    assert [sim for _, sim in hits] == sorted((sim for _, sim in hits), reverse=True)


def test_ties_are_broken_by_insertion_index() -> None:
    a, b, c = _unit([[1, 0, 0, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0, 0]])
    # One best entry, then a group of 30 exact duplicates that straddles k, then the rest.
    rows = [c] * 5 + [b] * 15 + [a] + [b] * 15 + [c] * 5
    index = MemoryIndex(_ids(len(rows)), np.stack(rows))
    hits = index.search(a, 6)
    assert [entry for entry, _ in hits] == ["e20", "e5", "e6", "e7", "e8", "e9"]
    assert hits[1][1] == hits[5][1]


def test_search_is_deterministic_over_many_duplicates() -> None:
    pool = _random_unit(6, seed=3)
    choice = np.random.default_rng(4).integers(0, len(pool), size=200)
    index = MemoryIndex(_ids(200), pool[choice])
    query = _random_unit(1, seed=5)[0]
    pool_sims = pool.astype(np.float64) @ query.astype(np.float64)
    expected = sorted(range(200), key=lambda i: (-pool_sims[choice[i]], i))[:37]
    first = index.search(query, 37)
    assert [entry for entry, _ in first] == [f"e{i}" for i in expected]
    assert index.search(query, 37) == first


def test_k_larger_than_n_returns_all_entries() -> None:
    index = MemoryIndex(_ids(3), _random_unit(3, seed=6))
    hits = index.search(_random_unit(1, seed=7)[0], 10)
    assert sorted(entry for entry, _ in hits) == ["e0", "e1", "e2"]
    assert len(index) == 3 and index.dim == DIM and index.ids == ("e0", "e1", "e2")


def test_empty_index_returns_nothing() -> None:
    index = MemoryIndex([], np.empty((0, DIM), dtype=np.float32))
    assert index.search(_random_unit(1, seed=8)[0], 3) == []


def test_query_may_be_a_row_matrix_or_float64() -> None:
    index = MemoryIndex(_ids(4), _random_unit(4, seed=9))
    query = _random_unit(1, seed=10)
    assert index.search(query, 2) == index.search(query[0], 2) == index.search(query[0].astype(np.float64), 2)


BAD_BUILDS: dict[str, tuple[Sequence[str], npt.NDArray[np.generic], EncoderInfo | None, str]] = {
    "one_dimensional": (["e0"], _random_unit(1, seed=0)[0], None, r"expected an \(n, dim\) array"),
    "float64": (_ids(2), _random_unit(2, seed=0).astype(np.float64), None, "dtype float32"),
    "zero_dim": (_ids(2), np.empty((2, 0), dtype=np.float32), None, "dimension is 0"),
    "too_few_ids": (_ids(2), _random_unit(3, seed=0), None, "2 ids for 3 vectors"),
    "duplicate_id": (["e0", "e1", "e0"], _random_unit(3, seed=0), None, "duplicate id 'e0'"),
    "unnormalised": (_ids(2), 2 * _random_unit(2, seed=0), None, "vector of entry 'e0'.*L2 norm 2"),
    "nan": (_ids(2), np.full((2, DIM), np.nan, dtype=np.float32), None, "non-finite"),
    "encoder_dim": (
        _ids(2),
        _random_unit(2, seed=0),
        EncoderInfo(encoder_id="minilm:all-MiniLM-L6-v2", weights_sha256="0" * 64, dim=384),
        "dimension 8, but encoder 'minilm:all-MiniLM-L6-v2' has 384",
    ),
}


@pytest.mark.parametrize(("ids", "vectors", "encoder", "match"), BAD_BUILDS.values(), ids=BAD_BUILDS.keys())
def test_bad_builds_are_refused(
    ids: Sequence[str], vectors: npt.NDArray[np.float32], encoder: EncoderInfo | None, match: str
) -> None:
    with pytest.raises(MemoryIndexError, match=match):
        MemoryIndex(ids, vectors, encoder=encoder)


BAD_QUERIES: dict[str, tuple[npt.NDArray[np.generic], int, str]] = {
    "dim_mismatch": (_unit(np.ones(DIM + 1)), 1, r"query: expected shape \(8,\), got \(9,\)"),
    "two_rows": (_random_unit(2, seed=11), 1, r"expected shape \(8,\), got \(2, 8\)"),
    "integers": (np.eye(DIM, dtype=np.int64)[0], 1, "expected a float vector"),
    "unnormalised": (np.full(DIM, 3.0, dtype=np.float32), 1, "query 'query'.*L2 norm"),
    "k_zero": (_random_unit(1, seed=12)[0], 0, "expected k >= 1"),
}


@pytest.mark.parametrize(("query", "k", "match"), BAD_QUERIES.values(), ids=BAD_QUERIES.keys())
def test_bad_queries_are_refused(query: npt.NDArray[np.float32], k: int, match: str) -> None:
    index = MemoryIndex(_ids(3), _random_unit(3, seed=13))
    with pytest.raises(MemoryIndexError, match=match) as caught:
        index.search(query, k)
    assert isinstance(caught.value, UsageError)
    assert str(caught.value).startswith("memory index: ")


def test_from_texts_with_minilm_retrieves_the_paraphrase(minilm: MiniLMEncoder) -> None:
    descriptions = ["turn on the stove", "put the black bowl on the plate", "open the top drawer"]
    index = MemoryIndex.from_texts(minilm, ["stove", "bowl", "drawer"], descriptions)
    assert index.encoder == minilm.info
    hits = index.search(minilm.encode(["place the black bowl onto the plate"])[0], 2)
    assert hits[0][0] == "bowl"
    assert hits[0][1] > hits[1][1]


def test_from_texts_refuses_mismatched_lengths(minilm: MiniLMEncoder) -> None:
    with pytest.raises(MemoryIndexError, match="2 ids for 1 texts"):
        MemoryIndex.from_texts(minilm, ["a", "b"], ["only one"])

"""unique_int_rows: np.unique(axis=0) answers from one packed key."""

from __future__ import annotations

import numpy as np
import pytest

from dchm.rows import unique_int_rows


@pytest.mark.parametrize("k", [1, 2, 3])
def test_unique_int_rows_equals_numpy_unique_axis0(k: int) -> None:
    rng = np.random.default_rng(k)
    a = rng.integers(-40, 60, size=(5000, k))
    a[:, 0] *= 1000  # spans of very different sizes
    want = np.unique(a, axis=0, return_inverse=True, return_counts=True)
    got = unique_int_rows(a, return_inverse=True, return_counts=True)
    for w, g in zip(want, got, strict=True):
        np.testing.assert_array_equal(np.asarray(w).reshape(g.shape), g)
    np.testing.assert_array_equal(unique_int_rows(a), np.unique(a, axis=0))
    rows, counts = unique_int_rows(a, return_counts=True)
    assert counts.sum() == len(a) and len(rows) == len(counts)


def test_unique_int_rows_edges() -> None:
    big = np.array([[0, 0], [2 ** 40, 2 ** 40], [0, 0]], np.int64)  # key would overflow
    rows, inv = unique_int_rows(big, return_inverse=True)
    np.testing.assert_array_equal(rows, [[0, 0], [2 ** 40, 2 ** 40]])
    np.testing.assert_array_equal(inv, [0, 1, 0])
    assert unique_int_rows(np.zeros((0, 2), np.int64)).shape == (0, 2)
    with pytest.raises(ValueError, match="integer"):
        unique_int_rows(np.zeros((3, 2), np.float32))

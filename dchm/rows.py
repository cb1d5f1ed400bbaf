"""Fast unique rows of small integer arrays (a helper of clustering and matching).

``np.unique(a, axis=0)`` sorts the rows as opaque byte strings, several times slower than a
1-D unique; rows of bounded integers pack into one int64 key instead, in the same
lexicographic order, so the answers are identical.
"""

from __future__ import annotations

import numpy as np

__all__ = ["unique_int_rows"]


def unique_int_rows(a: np.ndarray, *, return_inverse: bool = False,
                    return_counts: bool = False
                    ) -> np.ndarray | tuple[np.ndarray, ...]:
    """``np.unique(a, axis=0, ...)`` for a (N, K) integer array, via one packed int64 key.

    Each column is shifted to start at 0 and the columns are combined in mixed radix (the
    first column most significant), so the unique rows come out in ``np.unique``'s
    lexicographic order. Falls back to ``np.unique(axis=0)`` when the packed key would not
    fit in 63 bits.

    a: (N, K) integers. Returns the (M, K) int64 unique rows, then (N,) int64 inverse and
    (M,) int64 counts when asked, as ``np.unique`` does.
    """
    a = np.asarray(a)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"unique_int_rows: expected a (N, K) integer array, got "
                         f"{a.dtype} {a.shape}")
    a = a.astype(np.int64, copy=False)
    n, k = a.shape
    if n == 0 or k == 0:
        return np.unique(a, axis=0, return_inverse=return_inverse,
                         return_counts=return_counts)
    lo = a.min(axis=0)
    span = a.max(axis=0) - lo + 1
    if float(np.prod(span.astype(np.float64))) >= 2.0 ** 62:
        return np.unique(a, axis=0, return_inverse=return_inverse,
                         return_counts=return_counts)
    key = np.zeros(n, np.int64)
    for j in range(k):
        key = key * span[j] + (a[:, j] - lo[j])
    res = np.unique(key, return_inverse=return_inverse, return_counts=return_counts)
    ukey = res[0] if isinstance(res, tuple) else res
    rows = np.empty((ukey.size, k), np.int64)
    rest = ukey.copy()
    for j in range(k - 1, -1, -1):
        rows[:, j] = rest % span[j] + lo[j]
        rest //= span[j]
    if not isinstance(res, tuple):
        return rows
    out: list[np.ndarray] = [rows]
    i = 1
    if return_inverse:
        out.append(np.asarray(res[i]).reshape(-1).astype(np.int64, copy=False))
        i += 1
    if return_counts:
        out.append(np.asarray(res[i]).astype(np.int64, copy=False))
    return tuple(out)

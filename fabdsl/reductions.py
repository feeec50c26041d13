"""Sums over the steps of (..., K) arrays: per state, as BLAS matrix-vector products, and
whole dot products.

numpy's sum over the leading axes of a narrow array runs a K-long inner loop per step
(12 000 steps x K = 8: 180 us), einsum takes 45-90 us, a matrix-vector product 15-20 us.
These sums are most of what an iteration does besides the forward-backward pass on small
data. A fit holds BLAS to one thread (`fabdsl.engine.search.run_search`), which is also
what makes the products' rounding the same in every process of a ``jobs`` run.
"""

from __future__ import annotations

import numpy as np


def column_sums(a: np.ndarray) -> np.ndarray:
    """(K,) sum of `a` (..., K) over all its leading axes."""
    rows = a.reshape(-1, a.shape[-1])
    return np.ones(rows.shape[0]) @ rows


def weighted_column_sums(coef: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(K,) sum of coef[...] a[..., k] over the leading axes; `coef` has a's shape
    without its last axis."""
    rows = a.reshape(-1, a.shape[-1])
    return np.asarray(coef, dtype=float).reshape(-1) @ rows


def total_dot(a: np.ndarray, b: np.ndarray) -> float:
    """sum(a * b) of two (n, T, K) arrays, without the product array."""
    # einsum's own loop, not BLAS: a whole (n, T, K) dot product is where idle OpenBLAS
    # threads spinning on a busy machine made np.vdot 100 times slower (outside a fit,
    # BLAS is not held to one thread)
    return float(np.einsum("ijk,ijk->", a, b))

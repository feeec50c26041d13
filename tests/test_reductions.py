"""The step sums of fabdsl.reductions against numpy's own sums."""

from __future__ import annotations

import numpy as np
import pytest

from fabdsl.reductions import column_sums, total_dot, weighted_column_sums


@pytest.mark.parametrize("shape", [(400, 30, 8), (7, 1, 3), (0, 5, 4), (12000, 2)])
def test_column_sums_equal_numpy(shape):
    rng = np.random.default_rng(len(shape))
    a = rng.normal(size=shape)
    axes = tuple(range(len(shape) - 1))
    np.testing.assert_allclose(column_sums(a), a.sum(axis=axes), rtol=1e-12, atol=1e-12)
    coef = rng.uniform(size=shape[:-1])
    np.testing.assert_allclose(weighted_column_sums(coef, a),
                               (coef[..., None] * a).sum(axis=axes), rtol=1e-12, atol=1e-12)


def test_non_contiguous_and_boolean_inputs():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(50, 20, 6))[:, ::2, [5, 0, 3]]  # strided, fancy-indexed
    mask = rng.uniform(size=(50, 10)) > 0.5
    np.testing.assert_allclose(column_sums(a), a.sum(axis=(0, 1)), rtol=1e-12)
    np.testing.assert_allclose(weighted_column_sums(mask, a), a[mask].sum(axis=0), rtol=1e-12)


def test_total_dot_equals_numpy():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(2, 40, 30, 5))
    assert total_dot(a, b) == pytest.approx(float(np.sum(a * b)), rel=1e-12)

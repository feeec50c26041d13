"""Forward-backward against brute-force enumeration of every state path."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.special import logsumexp

from fabdsl.engine.forward_backward import forward_backward


def _random_stochastic(rng, shape):
    """Random row-stochastic matrices of the given shape (..., K, K)."""
    m = rng.gamma(0.7, size=shape) + 1e-3
    return m / m.sum(axis=-1, keepdims=True)


def _brute_force(log_e, log_p0, A, lengths):
    """Exact q, xi and log_z by enumerating all K^L paths of each sequence.

    Parameters
    ----------
    log_e : (n, T, K)
    log_p0 : (K,)
    A : (n or 1, T or 1, K, K), the matrix of step t at index t (index 0 unused)
    lengths : (n,)
    """
    n, T, K = log_e.shape
    q = np.zeros((n, T, K))
    xi = np.zeros((n, T, K, K))
    log_z = np.zeros(n)
    for i in range(n):
        L = int(lengths[i])
        paths = list(itertools.product(range(K), repeat=L))
        logp = np.empty(len(paths))
        for p, path in enumerate(paths):
            lp = log_p0[path[0]] + sum(log_e[i, t, path[t]] for t in range(L))
            for t in range(1, L):
                Ai = A[i if A.shape[0] > 1 else 0, t if A.shape[1] > 1 else 0]
                lp += np.log(Ai[path[t - 1], path[t]])
            logp[p] = lp
        log_z[i] = logsumexp(logp)
        prob = np.exp(logp - log_z[i])
        for p, path in enumerate(paths):
            for t in range(L):
                q[i, t, path[t]] += prob[p]
            for t in range(1, L):
                xi[i, t, path[t - 1], path[t]] += prob[p]
    return q, xi, log_z


def _run(log_e, log_p0, A, lengths):
    """forward_backward with a transition callable slicing A, collecting xi."""
    n, T, K = log_e.shape
    xi = np.full((n, T, K, K), np.nan)
    xi[:, 0] = 0.0
    calls = []

    def transition(t0, t1):
        calls.append((t0, t1))
        if A.shape[1] == 1:
            return A
        return A[:, t0:t1]

    def accumulate(t0, t1, block):
        assert block.shape == (n, t1 - t0, K, K)
        xi[:, t0:t1] = block

    q, log_z = forward_backward(log_e, log_p0, transition, lengths, accumulate)
    return q, xi, log_z, calls


CASES = [
    # (K, T, lengths, shared transition)
    (2, 5, [5, 1, 3, 4], False),
    (3, 5, [1, 5, 2, 4], False),
    (3, 4, [4, 1, 2], True),
    (2, 5, [3, 5, 1], True),
    (1, 3, [3, 1], True),
    (3, 1, [1, 1], False),  # T = 1: no transition at all
]


@pytest.mark.parametrize("K,T,lengths,shared", CASES)
def test_matches_enumeration(K, T, lengths, shared):
    """q, pairwise xi and log_z equal the brute-force posterior to 1e-10."""
    rng = np.random.default_rng(1000 * K + 10 * T + shared)
    lengths = np.array(lengths)
    n = len(lengths)
    log_e = rng.normal(scale=2.0, size=(n, T, K))
    log_p0 = np.log(_random_stochastic(rng, (K,)))
    A = _random_stochastic(rng, (1, 1, K, K) if shared else (n, T, K, K))
    q, xi, log_z, calls = _run(log_e, log_p0, A, lengths)
    q_bf, xi_bf, log_z_bf = _brute_force(log_e, log_p0, A, lengths)
    np.testing.assert_allclose(log_z, log_z_bf, rtol=0, atol=1e-10)
    np.testing.assert_allclose(q, q_bf, rtol=0, atol=1e-10)
    np.testing.assert_allclose(xi[:, 1:], xi_bf[:, 1:], rtol=0, atol=1e-10)
    # every step t >= 1 was covered by exactly one accumulate block
    covered = sorted({t for t0, t1 in calls for t in range(t0, t1)})
    assert covered == list(range(1, T))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_padding_is_ignored():
    """Garbage (huge, NaN) emissions beyond a sequence's end change nothing."""
    rng = np.random.default_rng(7)
    K, T = 3, 5
    lengths = np.array([2, 5, 1])
    log_e = rng.normal(size=(3, T, K))
    log_p0 = np.log(_random_stochastic(rng, (K,)))
    A = _random_stochastic(rng, (3, T, K, K))
    q, xi, log_z, _ = _run(log_e, log_p0, A, lengths)
    dirty = log_e.copy()
    pad = np.arange(T)[None, :] >= lengths[:, None]
    dirty[pad] = rng.normal(scale=500.0, size=(pad.sum(), K))
    dirty[0, 3, 1] = np.nan
    q2, xi2, log_z2, _ = _run(dirty, log_p0, A, lengths)
    np.testing.assert_allclose(log_z2, log_z, rtol=0, atol=1e-12)
    np.testing.assert_allclose(q2, q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xi2[:, 1:], xi[:, 1:], rtol=0, atol=1e-12)
    assert np.all(q[pad] == 0.0)
    assert np.all(xi[:, 1:][pad[:, 1:]] == 0.0)


def test_marginals_consistent_with_pairs():
    """Summing xi over the from-state gives q at t, over the to-state q at t-1."""
    rng = np.random.default_rng(11)
    K, T = 3, 5
    lengths = np.array([5, 3, 4])
    log_e = rng.normal(size=(3, T, K))
    log_p0 = np.log(_random_stochastic(rng, (K,)))
    A = _random_stochastic(rng, (3, T, K, K))
    q, xi, _, _ = _run(log_e, log_p0, A, lengths)
    mask = np.arange(T)[None, :] < lengths[:, None]
    pair_mask = mask[:, 1:]
    np.testing.assert_allclose(xi[:, 1:].sum(axis=2)[pair_mask], q[:, 1:][pair_mask], atol=1e-12)
    np.testing.assert_allclose(xi[:, 1:].sum(axis=3)[pair_mask], q[:, :-1][pair_mask],
                               atol=1e-12)


def _lse0(m):
    """logsumexp over axis 0 of a (K, K) array (a lean scipy.special.logsumexp)."""
    top = m.max(axis=0)
    return top + np.log(np.exp(m - top).sum(axis=0))


def _log_forward(log_e, log_p0, log_A):
    """log p(o_1..T) of one sequence by a log-space (logsumexp) forward recursion.

    log_A is (K, K) for every step, or (T, K, K) per step (index 0 unused).
    """
    la = log_p0 + log_e[0]
    for t in range(1, len(log_e)):
        la = _lse0(la[:, None] + (log_A if log_A.ndim == 2 else log_A[t])) + log_e[t]
    return logsumexp(la)


def test_log_forward_reference():
    """The test's own log-space recursion agrees with enumeration on a short chain."""
    rng = np.random.default_rng(2)
    K, T = 3, 5
    log_e = rng.normal(size=(1, T, K))
    log_p0 = np.log(_random_stochastic(rng, (K,)))
    A = _random_stochastic(rng, (1, T, K, K))
    _, _, log_z_bf = _brute_force(log_e, log_p0, A, np.array([T]))
    assert _log_forward(log_e[0], log_p0, np.log(A[0])) == pytest.approx(log_z_bf[0], abs=1e-12)


def test_long_chain_no_underflow():
    """20000 steps, K = 4: the plain product underflows, log_z still exact to 1e-10."""
    rng = np.random.default_rng(3)
    K, T = 4, 20000
    log_e = rng.normal(loc=-3.0, scale=2.0, size=(1, T, K))
    log_p0 = np.log(_random_stochastic(rng, (K,)))
    A = _random_stochastic(rng, (1, 1, K, K))
    # the unscaled likelihood is far below the smallest double
    assert np.sum(log_e.max(axis=-1)) < -800
    q, log_z = forward_backward(log_e, log_p0, lambda t0, t1: A, np.array([T]))
    reference = _log_forward(log_e[0], log_p0, np.log(A[0, 0]))
    assert np.exp(reference) == 0.0  # the naive product underflows
    assert np.isfinite(log_z[0])
    assert abs(log_z[0] - reference) <= 1e-10 * abs(reference)
    assert np.all(np.isfinite(q)) and np.all(q >= 0)
    np.testing.assert_allclose(q.sum(axis=-1), 1.0, rtol=0, atol=1e-10)


def test_long_chain_blocks_and_per_step_matrices():
    """Per-step matrices over many blocks: log_z matches the log-space recursion."""
    rng = np.random.default_rng(5)
    K, T = 4, 20000
    log_e = rng.normal(loc=-3.0, scale=2.0, size=(1, T, K))
    log_p0 = np.log(_random_stochastic(rng, (K,)))
    A = _random_stochastic(rng, (1, T, K, K))
    import fabdsl.engine.forward_backward as fb

    old = fb.BLOCK_BYTES
    fb.BLOCK_BYTES = 333 * K * K * 8  # force many blocks of an awkward length
    try:
        q, log_z = forward_backward(log_e, log_p0, lambda t0, t1: A[:, t0:t1], np.array([T]))
    finally:
        fb.BLOCK_BYTES = old
    reference = _log_forward(log_e[0], log_p0, np.log(A[0]))
    assert abs(log_z[0] - reference) <= 1e-10 * abs(reference)
    np.testing.assert_allclose(q.sum(axis=-1), 1.0, rtol=0, atol=1e-10)

"""Scaled forward-backward over many sequences at once.

Generic in the model: it takes per-step log-emissions, the log initial distribution and a
callable giving transition matrices for a block of steps, and hands pairwise posteriors
to a callable block by block, so no (n, T, K, K) array is ever held.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

BLOCK_BYTES = 32 * 2**20  # transition matrices and pairwise posteriors held at once
TINY = 1e-300


def _block_length(n: int, K: int, T: int) -> int:
    return int(max(1, min(T, BLOCK_BYTES // max(1, n * K * K * 8))))


def _step(A: np.ndarray, j: int) -> np.ndarray:
    """Matrix of step j of a block (n or 1, L or 1, K, K) -> (n or 1, K, K)."""
    return A[:, j] if A.shape[1] > 1 else A[:, 0]


def _predict(alpha: np.ndarray, At: np.ndarray) -> np.ndarray:
    """sum_i alpha[n, i] At[n, i, j]."""
    if At.shape[0] == 1:
        return alpha @ At[0]
    return np.einsum("ni,nij->nj", alpha, At)


def _pullback(At: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_j At[n, i, j] b[n, j]."""
    if At.shape[0] == 1:
        return b @ At[0].T
    return np.einsum("nij,nj->ni", At, b)


def forward_backward(
    log_e: np.ndarray,
    log_p0: np.ndarray,
    transition: Callable[[int, int], np.ndarray],
    lengths: np.ndarray,
    accumulate: Callable[[int, int, np.ndarray], None] | None = None,
):
    """Posterior marginals of a hidden Markov chain with arbitrary per-step emissions.

    Parameters
    ----------
    log_e : (n, T, K)
        Log emission of each step and state (any tilting already included).
    log_p0 : (K,)
        Log initial distribution.
    transition : callable
        ``transition(t0, t1)`` returns p(s_t = j | s_{t-1} = i) for t in [t0, t1) as an
        array (n or 1, t1 - t0 or 1, K, K).
    lengths : (n,)
        Steps of each sequence; steps beyond are ignored.
    accumulate : callable, optional
        ``accumulate(t0, t1, xi)`` receives the pairwise posteriors xi[i, t - t0, k', k] of
        steps t in [t0, t1) (zero beyond a sequence's end).

    Returns
    -------
    q : (n, T, K)
        Posterior marginals, zero beyond each sequence's end.
    log_z : (n,)
        Log normaliser of each sequence.
    """
    n, T, K = log_e.shape
    mask = np.arange(T)[None, :] < lengths[:, None]
    shift = np.where(mask, log_e.max(axis=-1), 0.0)
    e = np.exp(log_e - shift[..., None])
    alpha = np.empty((n, T, K))
    scale = np.ones((n, T))
    first = np.exp(log_p0)[None, :] * e[:, 0]
    scale[:, 0] = np.maximum(first.sum(axis=-1), TINY)
    alpha[:, 0] = first / scale[:, 0, None]
    L = _block_length(n, K, T)
    blocks = [(t0, min(T, t0 + L)) for t0 in range(1, T, L)]
    for t0, t1 in blocks:
        A = transition(t0, t1)
        for t in range(t0, t1):
            a = _predict(alpha[:, t - 1], _step(A, t - t0)) * e[:, t]
            c = np.maximum(a.sum(axis=-1), TINY)
            valid = mask[:, t]
            alpha[:, t] = np.where(valid[:, None], a / c[:, None], alpha[:, t - 1])
            scale[:, t] = np.where(valid, c, 1.0)
    log_z = np.log(scale).sum(axis=1) + shift.sum(axis=1)

    beta = np.ones((n, T, K))
    for t0, t1 in reversed(blocks):
        A = transition(t0, t1)
        xi = np.zeros((n, t1 - t0, K, K)) if accumulate is not None else None
        for t in range(t1 - 1, t0 - 1, -1):
            At = _step(A, t - t0)
            b = e[:, t] * beta[:, t] / scale[:, t, None]
            valid = mask[:, t]
            beta[:, t - 1] = np.where(valid[:, None], _pullback(At, b), 1.0)
            if xi is not None:
                pair = alpha[:, t - 1, :, None] * At * b[:, None, :]
                xi[:, t - t0] = np.where(valid[:, None, None], pair, 0.0)
        if accumulate is not None:
            accumulate(t0, t1, xi)
    q = alpha * beta * mask[..., None]
    return q, log_z

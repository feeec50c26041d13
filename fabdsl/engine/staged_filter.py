"""The forward filter whose step emission is revealed in stages (off-policy evaluation).

Off-policy estimators (`fabdsl.offline`) need, at every step t, the normaliser of each
part of the step's data given everything revealed before it (the observation, then the
action, then the reward), and the filter just before one of those parts. That is the
forward algorithm with each step's emission folded in stage by stage, renormalised after
each stage. :func:`forward_stages` runs it compiled (numba, the ``fast`` extra), one
sequence at a time over its steps, and falls back to a numpy loop over steps, vectorised
over sequences, without numba. Both give the same numbers up to rounding
(`tests/test_offline.py`).

Memory besides the inputs: the (S, n, T) normalisers and, if asked for, one (n, T, K)
filter.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from . import fb_driver


def forward_stages(stages: list[np.ndarray], log_p0: np.ndarray, A: np.ndarray,
                   index: np.ndarray | None, lengths: np.ndarray, keep: int | None = None
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """Forward algorithm whose step emission is a product of stages applied in order.

    Parameters
    ----------
    stages
        S arrays (n, T, K): log-densities of the parts of step t's data (observation,
        action, reward), in the order they are revealed.
    log_p0
        (K,) log initial distribution.
    A, index
        Transition matrices (M, K, K) and the (n, T) index of the matrix into each step
        (None when M = 1), as `fabdsl.inference.Chain`.
    lengths
        (n,) sequence lengths; steps past a length contribute 0.
    keep
        The stage whose filter to return (None: none).

    Returns
    -------
    log_norm : (S, n, T)
        log p(stage s of step t | everything revealed before it); their sum over stages and
        steps up to t is the prefix log-likelihood.
    before : (n, T, K) or None
        The filter just before stage `keep` of step t is folded in (past a sequence's
        length, its last filter).
    """
    stages = tuple(np.ascontiguousarray(s, dtype=np.float64) for s in stages)
    n, T, K = stages[0].shape
    p0 = np.exp(np.asarray(log_p0, dtype=np.float64))
    A = np.ascontiguousarray(A, dtype=np.float64)
    lengths = np.asarray(lengths, dtype=np.int64)
    if index is None or A.shape[0] == 1:
        A, index = A[:1], np.zeros((n, T), dtype=np.int64)
    index = np.ascontiguousarray(index, dtype=np.int64)
    if not fb_driver.available():
        return _forward_stages_numpy(stages, p0, A, index, lengths, keep)
    log_norm = np.zeros((len(stages), n, T))
    before = np.zeros((n, T, K) if keep is not None else (1, 1, K))
    _compiled()(stages, p0, A, index, lengths, -1 if keep is None else int(keep), log_norm,
                before)
    return log_norm, before if keep is not None else None


def _forward_stages_loop(stages, p0, A, index, lengths, keep, log_norm, before):
    """The compiled filter: sequence by sequence, step by step, the stages in turn.

    The operations are those of `_forward_stages_numpy` for one sequence: an impossible
    stage (total 0) keeps the filter and has log normaliser -inf."""
    S = len(stages)
    n, T, K = stages[0].shape
    alpha = np.empty(K)
    nxt = np.empty(K)
    for i in range(n):
        L = lengths[i]
        for k in range(K):
            alpha[k] = p0[k]
        for t in range(T):
            if t >= L:
                if keep >= 0:
                    for k in range(K):
                        before[i, t, k] = alpha[k]
                continue
            if t > 0:
                M = A[index[i, t]]
                for k in range(K):
                    nxt[k] = 0.0
                for j in range(K):
                    aj = alpha[j]
                    for k in range(K):
                        nxt[k] += aj * M[j, k]
                for k in range(K):
                    alpha[k] = nxt[k]
            for s in range(S):
                x = stages[s]
                if s == keep:
                    for k in range(K):
                        before[i, t, k] = alpha[k]
                top = -np.inf
                for k in range(K):
                    if alpha[k] > 0 and x[i, t, k] > top:
                        top = x[i, t, k]
                safe = top if np.isfinite(top) else 0.0
                total = 0.0
                for k in range(K):
                    nxt[k] = alpha[k] * np.exp(x[i, t, k] - safe)
                    total += nxt[k]
                log_norm[s, i, t] = (np.log(total) if total > 0 else -np.inf) + safe
                if total > 0:
                    for k in range(K):
                        alpha[k] = nxt[k] / total


@cache
def _compiled():
    import numba

    return numba.njit(cache=True, nogil=True)(_forward_stages_loop)


def _forward_stages_numpy(stages, p0, A, index, lengths, keep):
    """`forward_stages` without numba: a loop over steps, every operation over sequences."""
    S = len(stages)
    n, T, K = stages[0].shape
    log_norm = np.zeros((S, n, T))
    before = np.zeros((n, T, K)) if keep is not None else None
    alpha = np.broadcast_to(p0, (n, K)).copy()
    for t in range(T):
        running = (t < lengths)[:, None]
        if t > 0:
            M = A[index[:, t]]
            alpha = np.where(running, np.einsum("nj,njk->nk", alpha, M), alpha)
        for s, stage in enumerate(stages):
            if s == keep:
                before[:, t] = alpha
            x = stage[:, t]
            top = np.max(np.where(alpha > 0, x, -np.inf), axis=1, keepdims=True)
            safe = np.where(np.isfinite(top), top, 0.0)
            u = alpha * np.exp(x - safe)
            total = u.sum(axis=1, keepdims=True)
            with np.errstate(divide="ignore"):
                c = np.log(total[:, 0]) + safe[:, 0]
            log_norm[s, :, t] = np.where(running[:, 0], c, 0.0)
            ok = running & (total > 0)
            # an impossible step (c = -inf) keeps its filter: the weights there are 0 anyway
            alpha = np.where(ok, u / np.where(total > 0, total, 1.0), alpha)
    return log_norm, before

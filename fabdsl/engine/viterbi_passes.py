"""Viterbi's max-product recursions: a template, instantiated once per emission reader.

This file is the source of the compiled Viterbi of both decoding routes; it is not used
as it is imported. :func:`fabdsl.engine.decoding.viterbi_entries` writes its text,
followed by a reader and the lines that jit every function named in ``_JIT`` and the
reader's ``READER_JIT``, into one generated module per reader
(:mod:`fabdsl.engine.fb_modules`, which numba caches on disk), as
:mod:`fabdsl.engine.fb_driver` does with :mod:`fabdsl.engine.fb_passes`. In that module
the calls below resolve, through its globals, to that reader's functions:

- ``source(data, i) -> src``: what the reader needs of sequence i (a tuple), from its
  arrays ``data``;
- ``emit(src, t, le)``: ``le[k] = log e[t, k]``, step t's log emissions, for k < K.

The array route's reader (`fabdsl.engine.decoding`) copies a row of a precomputed
(n, T, K) array, ``src = (log_e[i],)``; the fused route's (`fabdsl.inference_fused`)
evaluates the family's generated log-density, ``src = (xs[i], seen[i], coef)``.

Per sequence: L its length, idx its index row (matrix of step t is ``idx[t]``; all zero
when M = 1). ``log_A[m, h, j] = log p(s_t = j | s_{t-1} = h)`` and ``log_AT[m, j, h]``
the same transposed: each loop reads along a row. Ties go to the lowest state.
"""

import numpy as np

# numba options of each recursion: none (strict IEEE semantics, as numpy's max-product)
_JIT = {
    "_forward": {},
    "_backward": {},
    "_trace_back": {},
    "_trace_forward": {},
    "_viterbi": {},
    "_split_forward": {},
    "_split_backward": {},
    "_split_trace_forward": {},
}

# Bound in each generated module: the reader's functions
source = emit = None


def _forward(src, log_p0, log_A, idx, m, delta):
    """delta[t, j] = max over paths into (t, j) of log p(path, data up to t), t <= m."""
    K = log_p0.shape[0]
    le = np.empty(K)
    emit(src, 0, le)
    for k in range(K):
        delta[0, k] = log_p0[k] + le[k]
    for t in range(1, m + 1):
        emit(src, t, le)
        a = log_A[idx[t]]
        for j in range(K):
            delta[t, j] = -np.inf
        # the loop over the to-state j innermost, along a row of a, and max() rather
        # than a branch: the compiler vectorises it (3 times faster at K = 8)
        for h in range(K):
            d = delta[t - 1, h]
            for j in range(K):
                delta[t, j] = max(delta[t, j], d + a[h, j])
        for j in range(K):
            delta[t, j] += le[j]


def _backward(src, log_AT, idx, m, L, beta):
    """beta[t - m, h] = max over paths from (t, h) of log p(data after t | s_t = h),
    m <= t < L."""
    K = beta.shape[1]
    le = np.empty(K)
    for k in range(K):
        beta[L - 1 - m, k] = 0.0
    for t in range(L - 2, m - 1, -1):
        emit(src, t + 1, le)
        a = log_AT[idx[t + 1]]  # a[j, h] = log p(j | h): the from-state innermost
        for h in range(K):
            beta[t - m, h] = -np.inf
        for j in range(K):
            g = le[j] + beta[t + 1 - m, j]
            for h in range(K):
                beta[t - m, h] = max(beta[t - m, h], g + a[j, h])


def _trace_back(delta, log_AT, idx, m, s, path):
    """The path from its state s at m back to step 0 through the stored deltas: one
    argmax per step, not K (no emission: the deltas hold them)."""
    K = delta.shape[1]
    path[m] = s
    for t in range(m, 0, -1):
        a = log_AT[idx[t]]
        best = -np.inf
        arg = 0
        for h in range(K):
            v = delta[t - 1, h] + a[s, h]
            if v > best:
                best = v
                arg = h
        s = arg
        path[t - 1] = s


def _trace_forward(src, beta, log_A, idx, m, L, s, path):
    """The path from its state s at m on to step L - 1 through the stored betas."""
    K = beta.shape[1]
    le = np.empty(K)
    path[m] = s
    for t in range(m, L - 1):
        emit(src, t + 1, le)
        a = log_A[idx[t + 1]]
        best = -np.inf
        arg = 0
        for j in range(K):
            v = a[s, j] + le[j] + beta[t + 1 - m, j]
            if v > best:
                best = v
                arg = j
        s = arg
        path[t + 1] = s


def _viterbi(data, log_p0, log_A, log_AT, index, lengths, path, log_prob):
    """Every sequence's path and its log-probability, one after another; a sequence of
    length 0 (one the caller splits over two threads, `_split_*`) is passed over."""
    n, T = path.shape
    K = log_p0.shape[0]
    delta = np.empty((T, K))
    for i in range(n):
        L = lengths[i]
        if L == 0:
            continue
        _forward(source(data, i), log_p0, log_A, index[i], L - 1, delta)
        s = 0
        for k in range(1, K):
            if delta[L - 1, k] > delta[L - 1, s]:
                s = k
        log_prob[i] = delta[L - 1, s]
        _trace_back(delta, log_AT, index[i], L - 1, s, path[i])


# One long sequence i on two threads (`fabdsl.engine.decoding.viterbi_compiled`): the
# forward over [0, m] beside the backward over [m, L), then the two traces from m

def _split_forward(data, i, log_p0, log_A, idx, m, delta):
    _forward(source(data, i), log_p0, log_A, idx, m, delta)


def _split_backward(data, i, log_AT, idx, m, L, beta):
    _backward(source(data, i), log_AT, idx, m, L, beta)


def _split_trace_forward(data, i, beta, log_A, idx, m, L, s, path):
    _trace_forward(source(data, i), beta, log_A, idx, m, L, s, path)

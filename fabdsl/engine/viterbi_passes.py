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
- ``emit(src, t, k) -> float``: log e[t, k], step t's log emission of state k. One
  scalar per call, inlined where it is used: filling a row buffer first took twice as
  long (the compiler must then assume its stores may alias the recursion's arrays).

The array route's reader (`fabdsl.engine.decoding`) copies a row of a precomputed
(n, T, K) array, ``src = (log_e[i],)``; the fused route's (`fabdsl.inference_fused`)
evaluates the family's generated log-density, ``src = (xs[i], seen[i], coef)``.

Per sequence: L its length, idx its index row (matrix of step t is ``idx[t]``; all zero
when M = 1). ``log_A[m, h, j] = log p(s_t = j | s_{t-1} = h)`` and ``log_AT[m, j, h]``
the same transposed: each loop reads along a row. Ties go to the lowest state.
"""

import numpy as np

# numba options of each recursion: strict IEEE semantics, as numpy's max-product. The
# recursions allocate nothing, so they run without numba's reference counting, as the
# forward-backward's passes do (see fb_passes)
_NO_RC = {"_nrt": False}
_JIT = {
    "_forward": _NO_RC,
    "_backward": _NO_RC,
    "_trace_back": _NO_RC,
    "_trace_forward": _NO_RC,
    "_viterbi": {},
    "_split_forward": {},
    "_split_backward": {},
}

# Bound in each generated module: the reader's functions
source = emit = None


def _forward(src, log_p0, log_AT, idx, m, delta):
    """delta[t, j] = max over paths into (t, j) of log p(path, data up to t), t <= m."""
    K = log_p0.shape[0]
    for k in range(K):
        delta[0, k] = log_p0[k] + emit(src, 0, k)
    for t in range(1, m + 1):
        a = log_AT[idx[t]]  # a[j, h] = log p(j | h): the from-state innermost
        for j in range(K):
            # a running maximum in a register, not in delta: stores into delta inside
            # the loop (which the compiler must assume may alias a) took twice as long
            best = -np.inf
            for h in range(K):
                v = delta[t - 1, h] + a[j, h]
                best = v if v > best else best
            delta[t, j] = best + emit(src, t, j)


def _backward(src, log_A, idx, m, L, beta):
    """beta[0, h] = max over paths from (m, h) of log p(data after m | s_m = h); for
    m < t < L, beta[t - m, j] is that maximum from (t, j) plus step t's log emission, the
    sum `_trace_forward` reads (so that it evaluates no emission)."""
    K = beta.shape[1]
    for k in range(K):
        beta[L - 1 - m, k] = 0.0
    for t in range(L - 2, m - 1, -1):
        for j in range(K):
            beta[t + 1 - m, j] += emit(src, t + 1, j)
        a = log_A[idx[t + 1]]  # a[h, j] = log p(j | h): the to-state innermost
        for h in range(K):
            best = -np.inf
            for j in range(K):
                v = beta[t + 1 - m, j] + a[h, j]
                best = v if v > best else best
            beta[t - m, h] = best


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


def _trace_forward(beta, log_A, idx, m, L, s, path):
    """The path from its state s at m on to step L - 1 through the sums `_backward`
    stored."""
    K = beta.shape[1]
    path[m] = s
    for t in range(m, L - 1):
        a = log_A[idx[t + 1]]
        best = -np.inf
        arg = 0
        for j in range(K):
            v = beta[t + 1 - m, j] + a[s, j]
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
        _forward(source(data, i), log_p0, log_AT, index[i], L - 1, delta)
        s = 0
        for k in range(1, K):
            if delta[L - 1, k] > delta[L - 1, s]:
                s = k
        log_prob[i] = delta[L - 1, s]
        _trace_back(delta, log_AT, index[i], L - 1, s, path[i])


# One long sequence i on two threads (`fabdsl.engine.decoding.viterbi_compiled`): the
# forward over [0, m] beside the backward over [m, L), then the two traces from m

def _split_forward(data, i, log_p0, log_AT, idx, m, delta):
    _forward(source(data, i), log_p0, log_AT, idx, m, delta)


def _split_backward(data, i, log_A, idx, m, L, beta):
    _backward(source(data, i), log_A, idx, m, L, beta)


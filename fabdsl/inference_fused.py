"""Viterbi with the log-density evaluated inside the max-product pass, for a model whose
one emission is a plain family the fused E-step can evaluate (`fabdsl.compiler.fused`):
the (n, T, K) log-density array is never written, which on long data is half the time of
`Decoder.viterbi` (docs/performance.md).

The family's generated scalar function ``logpdf(xs, t, coef, k)`` (its source and its
per-state coefficients) comes from `fabdsl.compiler.fused.fused_functions`, the same one
the fused E-step calls. The recursions are the array route's, written once in
`fabdsl.engine.viterbi_passes`: this module is only their emission reader, which
evaluates that function (`emit`). `fabdsl.engine.decoding.viterbi_entries` generates the
recursions with the reader and the function's source in one module (inlined into them),
kept on disk beside the fused kernels so that numba's cache serves them in the next
process (`fabdsl.engine.fb_modules`), and `fabdsl.engine.decoding.run_viterbi` runs it
(the two-thread split of a long sequence included). The results are the array path's up to
rounding of the log-densities (the generated function adds the same terms in another
order); paths differ only where two paths are equally probable to that rounding.
"""

from __future__ import annotations

import threading

import numpy as np

from .engine import decoding as kern

# From this many steps `Decoder.viterbi` takes the fused pass, where the model allows: below,
# the array's evaluation costs less than a first compile would
FUSED_MIN_STEPS = 2**18

_lock = threading.Lock()
_modules: dict = {}

# numba options of the reader's functions (see fabdsl.engine.viterbi_passes): the family's
# generated log-density and the reader inlined into the recursions (a call per step and
# state, as a separate function, took three times the recursion's own time); "contract"
# as the fused E-step's log-density has it (fused multiply-adds: rounding only)
_JIT = """{
    "logpdf": {"inline": "always", "fastmath": {"contract"}},
    "source": {},
    "emit": {"inline": "always"},
}"""
logpdf = None  # bound in the generated module: the family's function


# --- the reader: plain Python, jitted in the generated module (see viterbi_passes) ---------


def source(data, i):
    """Sequence i's data and observed steps, with the per-state coefficients."""
    xs, seen, coef = data
    return xs[i], seen[i], coef


def emit(src, t, k):
    """The family's log-density of step t for state k; 0 at a missing observation (it
    explains nothing)."""
    xs, seen, coef = src
    # evaluated at a missing step too (on NaN, harmless) and then selected: a branch
    # around the evaluation made the forward pass a third slower
    v = logpdf(xs, t, coef, k)
    return v if seen[t] else 0.0


def _module(fused):
    """The recursions with this reader and the family's generated log-density (its
    source, `FusedFamily.source`) in one module, kept in the fused kernels' folder for
    numba's cache (compiled in this process when there is none)."""
    from .compiler.fused import kernel_dir
    from .engine import fb_driver

    found = _modules.get(fused.source)  # (reading the reader's source takes a millisecond)
    if found is not None:
        return found
    with _lock:
        if fused.source not in _modules:
            reader = fb_driver.reader_text(source, emit, jit=_JIT,
                                           extra=f"import math\n\n{fused.source}")
            _modules[fused.source] = kern.viterbi_entries(reader, kernel_dir())
        return _modules[fused.source]


def fused_viterbi(decoder, dataset, split_min: int | None = None):
    """`(path, log_prob)` as `Decoder.viterbi` gives them, evaluated in the fused pass; None
    when the model cannot take it (a policy, a family the fused kernel cannot evaluate, no
    numba)."""
    from .compiler.fused import try_fused_functions

    model = decoder.model
    if model.policy is not None or not kern.numba_available():
        return None
    fam = model.observation
    fused = try_fused_functions(fam)
    if fused is None:
        return None
    values, params = decoder.state_values, decoder.params
    coef = np.ascontiguousarray(fused.coefficients(fam, values, params["emissions"][0]))
    xs = np.ascontiguousarray(dataset.observations, dtype=np.float64)
    n = xs.shape[0]
    seen = np.ascontiguousarray(~np.isnan(xs).any(axis=-1))
    A, index = model.transition_piece(dataset).indexed(params["transition"], values)
    log_p0 = np.asarray(model.initial_piece(n).log_probs(params["initial"]), dtype=float)
    return kern.run_viterbi(_module(fused), (xs, seen, coef), xs.shape[:2], log_p0, A, index,
                            dataset.lengths, split_min)

"""Viterbi with the log-densities evaluated inside the max-product pass, for a model whose
every emission (an observation, a policy, further streams) is a plain family the fused
E-step can evaluate (`fabdsl.compiler.fused`): the (n, T, K) log-density array is never
written, which on long data is half the time of `Decoder.viterbi` (docs/performance.md).

Each family's generated scalar function ``logpdf(xs, t, coef, k)`` (its source and its
per-state coefficients) comes from `fabdsl.compiler.fused.fused_functions`, the same one
the fused E-step calls; the step's log emission is their sum, as in the array route
(decoding weighs no policy by rewards). The recursions are the array route's, written once in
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

# numba options of the reader's functions (see fabdsl.engine.viterbi_passes): the families'
# generated log-densities and the reader inlined into the recursions (a call per step and
# state, as a separate function, took three times the recursion's own time); "contract"
# as the fused E-step's log-density has it (fused multiply-adds: rounding only)
_INLINE = '{"inline": "always", "fastmath": {"contract"}}'


# --- the reader, generated for the number of emissions (see viterbi_passes) -------------------
#
# Per sequence, src holds for each emission e its data xs (T, width_e), its explained steps
# seen (T,) and its per-state coefficients coef (D, width_e, K). Each log-density is
# evaluated at a missing step too (on NaN, harmless) and then selected: a branch around
# the evaluation made the forward pass a third slower.


def _reader(E: int) -> str:
    """``source`` and ``emit`` for E emissions, the family functions named logpdf0..."""
    names = ", ".join(f"x{e}, s{e}, c{e}" for e in range(E))
    lines = ["def source(data, i):", f"    {names} = data",
             "    return " + ", ".join(f"x{e}[i], s{e}[i], c{e}" for e in range(E)), "",
             "def emit(src, t, k):",
             '    """The emissions\' log-density of step t for state k; a missing value '
             'explains nothing."""', f"    {names} = src"]
    for e in range(E):
        lines.append(f"    v{e} = logpdf{e}(x{e}, t, c{e}, k)")
    lines.append("    return " + " + ".join(f"(v{e} if s{e}[t] else 0.0)" for e in range(E)))
    jit = ", ".join([f'"logpdf{e}": {_INLINE}' for e in range(E)]
                    + ['"source": {}', '"emit": {"inline": "always"}'])
    return "\n".join(lines) + f"\n\nREADER_JIT = {{{jit}}}\n"


def _module(sources: tuple[str, ...]):
    """The recursions with the reader and the families' generated log-densities (their
    sources, `FusedFamily.source`, renamed logpdf0, ...) in one module, kept in the fused
    kernels' folder for numba's cache (compiled in this process when there is none)."""
    from .compiler.fused import kernel_dir

    found = _modules.get(sources)
    if found is not None:
        return found
    with _lock:
        if sources not in _modules:
            families = [src.replace("def logpdf(", f"def logpdf{e}(")
                        .replace("def stats(", f"def _stats{e}(")
                        for e, src in enumerate(sources)]
            reader = "\n\n".join(["import math", *families, _reader(len(sources))])
            _modules[sources] = kern.viterbi_entries(reader, kernel_dir())
        return _modules[sources]


def fused_viterbi(decoder, dataset, split_min: int | None = None):
    """`(path, log_prob)` as `Decoder.viterbi` gives them, evaluated in the fused pass; None
    when the model cannot take it (a family the fused kernel cannot evaluate, such as a
    mixture policy or a family of inputs, or no numba)."""
    from .compiler.fused import try_fused_functions

    if not kern.numba_available():
        return None
    columns = decoder.model.emission_columns(dataset)
    fused = [None if getattr(fam, "covariates", None) else try_fused_functions(fam)
             for fam, _, _ in columns]
    if any(f is None for f in fused):
        return None
    values, params = decoder.state_values, decoder.params
    arrays = []
    for (fam, x, _), f, pe in zip(columns, fused, params["emissions"], strict=True):
        xs = np.ascontiguousarray(x, dtype=np.float64)
        if xs.ndim == 2:
            xs = xs[..., None]
        arrays += [xs, np.ascontiguousarray(~np.isnan(xs).any(axis=-1)),
                   np.ascontiguousarray(f.coefficients(fam, values, pe))]
    n, T = arrays[0].shape[:2]
    model = decoder.model
    A, index = model.transition_piece(dataset).indexed(params["transition"], values)
    log_p0 = np.asarray(model.initial_piece(n).log_probs(params["initial"]), dtype=float)
    return kern.run_viterbi(_module(tuple(f.source for f in fused)), tuple(arrays), (n, T),
                            log_p0, A, index, dataset.lengths, split_min)

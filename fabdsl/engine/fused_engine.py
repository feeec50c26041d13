"""The FABPS iteration with a fused E-step, for a model whose one emission allows it.

The compiled kernel of `Engine` reads an (n, T, K) array of log-densities that numpy
built, and the M-step and the criterion then read the posterior again with the data. On
long data that memory traffic, not arithmetic, is the cost. Here the emission evaluates
its log-density inside the forward-backward pass and reduces the posterior to its
M-step's sufficient statistics as it is formed (`Emission.fused_pass`); the M-step and
the criterion's E_q[log f] then come from those sums (`fused_mstep`, `fused_expected`).
The posterior is still written, since shrinkage, moves and the next FAB factors use it.

It is the same iteration: the tests compare it with `Engine` step by step and fit by fit.
"""

from __future__ import annotations

import weakref

import numpy as np

from . import fb_compiled
from .criterion import fab_scales
from .fabps import Engine, FitOptions

# Below this many steps the numba compile of a generated kernel (5 to 8 s per family and
# threading mode, once per process) costs more than fusing saves (measured: about 25 ms
# an iteration at 10^5 steps, K = 6), so ``kernel="auto"`` keeps the compiled kernel.
FUSED_MIN_STEPS = 2**18


def fusable(problem) -> str | None:
    """Why `problem` cannot use the fused E-step, or None if it can."""
    if not fb_compiled.available():
        return "it needs numba: pip install 'fabdsl[fast]'"
    if len(problem.emissions) != 1:
        return "it takes a model with one emission (an observation family and no policy)"
    e = problem.emissions[0]
    if e.weighted or e.nested or not e.fusable():
        return (f"the {e.role} family needs a closed-form M-step whose log-density numba "
                f"can evaluate")
    return None


def make_engine(problem, options: FitOptions, progress=None) -> Engine:
    """The engine `options.kernel` asks for: fused where chosen and possible."""
    if options.kernel == "fused":
        reason = fusable(problem)
        if reason is not None:
            raise ValueError(f"kernel 'fused' is not available for this model: {reason}")
        return FusedEngine(problem, options, progress)
    if (options.kernel == "auto" and int(problem.mask.sum()) >= FUSED_MIN_STEPS
            and fusable(problem) is None):
        return FusedEngine(problem, options, progress)
    return Engine(problem, options, progress)


class FusedEngine(Engine):
    """`Engine` with the E-step, the emission's M-step and E_q[log f] from one fused pass."""

    def __init__(self, problem, options: FitOptions, progress=None):
        super().__init__(problem, options, progress)
        self.emission = problem.emissions[0]
        self._last = None  # (weak reference to the posterior, the pass's sums)

    def _pass_of(self, q):
        """(sums, state values) of the fused pass that made `q`; None for any other q."""
        if self._last is not None and self._last[0]() is q:
            return self._last[1:]
        return None

    def estep_logs(self, states, params):
        return None  # the fused pass evaluates the log-density itself

    def estep(self, states, params, logs, w, q_prev, penalise=True):
        K = len(states)
        values = self.p.values[states]
        terms = self.penalty_terms(K, w, params) if penalise else []
        scales = fab_scales(terms, [t.occupancy(q_prev) for t in terms]) if terms else []
        tilt = {t.label: -s for t, s in zip(terms, scales, strict=True)}
        trans, tp = self.p.transition, params["transition"]
        A, index = trans.indexed(tp, values)
        log_p0 = self.p.initial.log_probs(params["initial"])
        previous = self._pass_of(q_prev)
        q, sums = self.emission.fused_pass(
            params["emissions"][0], values, q_prev, self.p.lengths, log_p0, A, index,
            tilt.get(self.emission.role), tilt.get("transition"),
            previous[0] if previous is not None else None)
        result = sums.result
        stats = trans.new_stats(K)
        trans.accumulate_counts(stats, result.counts)
        self._last = (weakref.ref(q), sums, values)
        log_z = float(np.sum(result.log_z))
        expected = self.expected_from(result.expected, result.first, stats, params)
        return q, stats, float(log_z - expected), log_z

    def emission_mstep(self, i: int, q, w, values, previous) -> dict:
        found = self._pass_of(q)
        if found is None or previous is None:  # a start or a merge: from the posterior
            return super().emission_mstep(i, q, w, values, previous)
        return self.emission.fused_mstep(found[0], values, previous)

    def expected_log_star(self, q, logs, w, trans_stats, params) -> float:
        found = self._pass_of(q)
        if found is None:
            return super().expected_log_star(q, logs, w, trans_stats, params)
        sums, values = found
        dot = self.emission.fused_expected(sums, values, params["emissions"][0])
        return self.expected_from(dot, self.first_steps(q), trans_stats, params)

    def first_steps(self, q) -> np.ndarray:
        found = self._pass_of(q)
        if found is None:
            return super().first_steps(q)
        sums, _values = found
        return sums.result.first  # the pass summed it

    def criterion(self, states, q, w, entropy, trans_stats, params, logs) -> float:
        if logs is None and self._pass_of(q) is None:  # not a fused pass's posterior
            logs = self.emission_logs(states, params)
        return super().criterion(states, q, w, entropy, trans_stats, params, logs)

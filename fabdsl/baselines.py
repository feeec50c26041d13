"""Baselines of the paper's tables: a grid of maximum-likelihood fits over K (and J).

`fit_bic` is the BIC grid search of spec §3: for each K in a range (and, for a mixture
policy, each number of components J), plain EM at that fixed size (``criterion="ml"``,
no moves) over restarts, scored by

    BIC = log-likelihood − (D_total / 2) log(Σ_i T_i),

with D_total every free parameter of the model at that size, counted from the compiled
counts as the wFIC penalties count them. The BIC-best fit is returned, with the whole
grid. `fit_cv` scores the same grid by the held-out log-likelihood of k-fold
cross-validation over sequences instead.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable, Iterable

import numpy as np
import sympy as sp

from .api import fit, load_data, load_model
from .compiler.family import K_SYMBOL
from .compiler.linear import S_SYMBOL, CompiledLinearGaussian
from .compiler.mixture import J_SYMBOL, CompiledMixture
from .compiler.model import CompiledModel, compile_model
from .errors import FabdslError
from .language.structured import Mixture
from .result import FitResult

__all__ = ["fit_bic", "fit_cv", "n_parameters", "with_max_components"]


def n_parameters(compiled: CompiledModel, states: np.ndarray, params: dict) -> int:
    """D_total: the free parameters of a fitted model of K = len(states) states.

    Per state, each family's count (a mixture's J_k (D_c + 1) − 1 with J_k its active
    components, a linear-Gaussian policy's selected features + intercept + scale) and the
    transition's per-from-state count; then the global groups (a shared nearest-rank
    vector, a learned initial distribution). These are the D of the wFIC penalties.
    """
    K = len(states)
    total = 0
    for fam, p in zip(compiled.families, params["emissions"], strict=True):
        for k in range(K):
            total += _state_count(fam, p, k)
    counts = compiled.counts()
    for key in ("global transition", "global initial"):
        total += int(sp.sympify(counts[key]).subs(K_SYMBOL, K))
    return total + K * int(sp.sympify(counts["transition"]).subs(K_SYMBOL, K))


def _state_count(fam, params: dict, k: int) -> int:
    """Free parameters of state k in one family, at its chosen complexity."""
    expr = sp.sympify(fam.count)
    if isinstance(fam, CompiledMixture):
        expr = expr.subs(J_SYMBOL, int(np.sum(params["active"][k] > 0)))
    elif isinstance(fam, CompiledLinearGaussian):
        expr = expr.subs(S_SYMBOL, int(np.sum(params["selected"][k] > 0)))
    return int(expr)


def with_max_components(model, J: int) -> CompiledModel:
    """The model with its mixture policy limited to at most `J` components per state.

    The declaration is copied with a new `fd.Mixture` (same component family and
    `min_weight`); the copy keeps the model file's source, so results name the same file.
    """
    compiled = load_model(model)
    if not isinstance(compiled.policy, CompiledMixture):
        raise FabdslError(f"model {compiled.name!r}: a number of components J needs a policy "
                          f"declared as fd.Mixture(...)")
    if not isinstance(J, (int, np.integer)) or isinstance(J, bool) or J < 1:
        raise FabdslError(f"number of components J must be an integer of at least 1, got {J!r}")
    decl = compiled.declaration
    act = decl.variables["action"]
    mix = act.family
    variant = copy.copy(decl)  # shallow: shares the symbols, so the expressions stay valid
    variant.variables = dict(decl.variables)
    variant.variables["action"] = dataclasses.replace(
        act, family=Mixture(mix.component, max_components=int(J), min_weight=mix.min_weight))
    return compile_model(variant, where=compiled.where, source=compiled.source)


def _grid_points(compiled: CompiledModel, k_range, j_range) -> tuple[list[int], list | None]:
    ks = _int_list(range(1, compiled.n_max + 1) if k_range is None else k_range, "k_range")
    bad = [k for k in ks if k > compiled.n_max]
    if bad:
        raise FabdslError(f"k_range reaches K = {max(bad)}, but model {compiled.name!r} "
                          f"declares at most {compiled.n_max} states (fd.States(max=...))")
    mixture = isinstance(compiled.policy, CompiledMixture)
    if j_range is not None and not mixture:
        raise FabdslError(f"j_range: model {compiled.name!r} has no fd.Mixture policy, so it "
                          f"has no number of components to choose")
    if mixture:
        js = _int_list(range(1, compiled.policy.J + 1) if j_range is None else j_range,
                       "j_range")
        return ks, js
    return ks, None


def _int_list(values: Iterable, name: str) -> list[int]:
    try:
        given = list(values)
        out = [int(v) for v in given]
    except (TypeError, ValueError):
        raise FabdslError(f"{name} must be integers, got {values!r}") from None
    if not out or any(v < 1 for v in out) or any(int(v) != v for v in given):
        raise FabdslError(f"{name} must be a non-empty range of integers of at least 1, "
                          f"got {given!r}")
    return sorted(set(out))


def _variants(compiled, ks, js):
    """(K, J or None, model) for every grid point; each mixture variant compiled once."""
    if js is None:
        return [(K, None, compiled) for K in ks]
    models = {J: with_max_components(compiled, J) for J in js}
    return [(K, J, models[J]) for K in ks for J in js]


def _ml_options(restarts, seed, max_iter, tol, options) -> dict:
    fixed = sorted(set(options) & {"criterion", "max_states"})
    if fixed:
        raise FabdslError(f"a grid baseline sets {', '.join(fixed)} itself at each grid point; "
                          f"give the numbers of states with k_range")
    extra = {k: v for k, v in options.items() if k not in ("moves", "merge")}
    return dict(criterion="ml", restarts=restarts, seed=seed, max_iter=max_iter, tol=tol,
                moves=False, **extra)


def fit_bic(model, data, k_range: Iterable[int] | None = None,
            j_range: Iterable[int] | None = None, restarts: int = 3, seed: int = 0,
            max_iter: int = 300, tol: float = 1e-7, progress: Callable | None = None,
            **options) -> FitResult:
    """The BIC baseline (spec §3): ML fits over a grid of K (and J), the BIC-best kept.

    Parameters
    ----------
    model, data
        As for `fd.fit`.
    k_range
        Numbers of states to fit (default 1 to the model's maximum).
    j_range
        For a model whose policy is `fd.Mixture`: numbers of components per state
        (default 1 to its `max_components`); an error for any other model.
    restarts, seed, max_iter, tol, progress, **options
        Passed to each ``fd.fit(..., criterion="ml", max_states=K, moves=False)``.

    Returns
    -------
    FitResult
        The fit with the highest BIC, with ``criterion="bic"``, ``wfic`` its BIC, and
        ``grid``: one dict per grid point with ``n_states``, ``n_components`` (mixtures),
        ``log_likelihood``, ``n_params``, ``bic`` and ``seconds``.
    """
    compiled = load_model(model)
    data = load_data(data, compiled)
    ks, js = _grid_points(compiled, k_range, j_range)
    log_n = float(np.log(data.n_steps))
    opts = _ml_options(restarts, seed, max_iter, tol, options)
    started = time.perf_counter()
    grid, best, best_bic = [], None, -np.inf
    for K, J, variant in _variants(compiled, ks, js):
        t0 = time.perf_counter()
        res = fit(variant, data, max_states=K, progress=progress, **opts)
        D = n_parameters(res.model, res.states, res.params)
        bic = res.train_log_likelihood - 0.5 * D * log_n
        entry = {"n_states": K}
        if J is not None:
            entry["n_components"] = J
        entry.update(log_likelihood=res.train_log_likelihood, n_params=D, bic=bic,
                     seconds=time.perf_counter() - t0)
        grid.append(entry)
        if bic > best_bic:
            best, best_bic = res, bic
    return _grid_result(best, "bic", best_bic, grid, ks, js, started,
                        {"n_steps": data.n_steps})


def fit_cv(model, data, k_range: Iterable[int] | None = None,
           j_range: Iterable[int] | None = None, folds: int = 5, restarts: int = 3,
           seed: int = 0, max_iter: int = 300, tol: float = 1e-7,
           progress: Callable | None = None, **options) -> FitResult:
    """Cross-validated choice of K (and J): held-out log-likelihood by k-fold over sequences.

    The sequences are shuffled with `seed` and split into `folds` groups; for each grid
    point, ML is fitted on all groups but one and scored on the one left out, summed
    over the folds. The best grid point is then refitted on all the data and returned,
    with ``criterion="cv"``, ``wfic`` its summed held-out log-likelihood, and ``grid``
    (``n_states``, ``n_components``, ``cv_log_likelihood``, ``fold_log_likelihoods``,
    ``seconds``).
    """
    compiled = load_model(model)
    data = load_data(data, compiled)
    if not isinstance(folds, (int, np.integer)) or isinstance(folds, bool) or folds < 2:
        raise FabdslError(f"folds must be an integer of at least 2, got {folds!r}")
    if data.n_sequences < folds:
        raise FabdslError(f"{folds}-fold cross-validation needs at least {folds} sequences; "
                          f"{data.source} has {data.n_sequences}")
    ks, js = _grid_points(compiled, k_range, j_range)
    opts = _ml_options(restarts, seed, max_iter, tol, options)
    order = np.random.default_rng(seed).permutation(data.n_sequences)
    groups = np.array_split(order, folds)
    started = time.perf_counter()
    grid, best_point, best_score = [], None, -np.inf
    for K, J, variant in _variants(compiled, ks, js):
        t0 = time.perf_counter()
        scores = []
        for f, test in enumerate(groups):
            train = np.setdiff1d(order, test)
            res = fit(variant, data.sequences(train, f"fold {f} training"), max_states=K,
                      progress=progress, **opts)
            scores.append(res.log_likelihood(data.sequences(test, f"fold {f} held out")))
        entry = {"n_states": K}
        if J is not None:
            entry["n_components"] = J
        entry.update(cv_log_likelihood=float(np.sum(scores)),
                     fold_log_likelihoods=[float(s) for s in scores],
                     seconds=time.perf_counter() - t0)
        grid.append(entry)
        if entry["cv_log_likelihood"] > best_score:
            best_point, best_score = (K, variant), entry["cv_log_likelihood"]
    K, variant = best_point
    best = fit(variant, data, max_states=K, progress=progress, **opts)
    return _grid_result(best, "cv", best_score, grid, ks, js, started,
                        {"folds": int(folds)})


def _grid_result(best: FitResult, criterion, value, grid, ks, js, started,
                 extra) -> FitResult:
    """The kept fit, relabelled: its criterion is the grid's, its time the whole grid's."""
    options = {**best.options, "baseline": criterion, "k_range": ks, "j_range": js, **extra}
    return dataclasses.replace(best, criterion=criterion, wfic=float(value), grid=grid,
                               options=options, seconds=time.perf_counter() - started)

"""The Python API: the same operations as the command line, on objects.

>>> import fabdsl as fd
>>> model = fd.load_model("models/paper_synthetic.py")
>>> data = fd.load_data("examples/paper_synthetic.npz", model)
>>> result = fd.fit(model, data, seed=0)
>>> result.n_states, result.wfic
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .compiler.model import CompiledModel, compile_model
from .engine.fabps import Engine, FitOptions
from .engine.search import run_search
from .errors import FabdslError
from .guards import check_fit_memory
from .io.data import Dataset, concatenate, dataset_from_arrays
from .io.data import load_data as _load_data
from .io.modelfile import load_model_file
from .io.params import params_from_json
from .io.tables import is_dataframe
from .language.model import Model
from .result import FitResult, read_result
from .simulate import simulate as _simulate


def load_model(path_or_model: str | Path | Model) -> CompiledModel:
    """Compile a model file (Python code, executed) or an `fd.Model` declaration.

    Parameters
    ----------
    path_or_model
        A model file path (its code runs: load only files you trust), an `fd.Model`, or a
        compiled model (returned as it is).

    Returns
    -------
    CompiledModel
        The checked declaration with its compiled families (`describe()` is what
        ``fabdsl check`` prints).
    """
    if isinstance(path_or_model, CompiledModel):
        return path_or_model
    if isinstance(path_or_model, Model):
        return compile_model(path_or_model)
    return load_model_file(path_or_model)


def load_data(path_or_arrays, model, *, sequence: str | None = None,
              order: str | None = None) -> Dataset:
    """Read a data file (or a dict of arrays, or a pandas DataFrame) and validate it
    against the model.

    Parameters
    ----------
    path_or_arrays
        A data file path (.npz, or a table: .csv, .tsv, .parquet); a list of paths, a data
        set in shards (each is validated, errors name the file, and their sequences are
        taken in order); a dict of arrays with the data file's keys; a pandas DataFrame; a
        `Dataset` (returned as it is); or `fd.Sequences`. A table (the ``tables`` extra) is
        in long format, one row per step; see docs/file-formats.md.
    model
        A model file path, an `fd.Model` or a compiled model.
    sequence
        A table's column of sequence ids (None: one sequence).
    order
        A table's column that orders the steps within a sequence (None: the rows' order).

    Returns
    -------
    Dataset
        The sequences padded to the longest, with their lengths.
    """
    model = load_model(model)
    if isinstance(path_or_arrays, Dataset):
        return path_or_arrays
    if hasattr(path_or_arrays, "dataset") and isinstance(path_or_arrays.dataset, Dataset):
        return path_or_arrays.dataset  # fd.Sequences
    if isinstance(path_or_arrays, dict):
        return dataset_from_arrays(model, path_or_arrays)
    if isinstance(path_or_arrays, np.ndarray):
        raise FabdslError(
            f"data given as a numpy array of shape {path_or_arrays.shape}; give a dict of "
            f"arrays such as {{'observations': array}} (with 'actions', 'lengths', ... as "
            f"the model needs: docs/file-formats.md), a data file path or a Dataset")
    if isinstance(path_or_arrays, (list, tuple)):
        paths = _shard_paths(path_or_arrays)
        if len(paths) == 1:
            return _load_data(paths[0], model, sequence, order)
        parts = [_load_data(p, model, sequence, order) for p in paths]
        return concatenate(parts, f"data files {', '.join(map(str, paths))}")
    if not isinstance(path_or_arrays, (str, Path)) and not is_dataframe(path_or_arrays):
        raise FabdslError(f"data must be a data file path, a list of them, a dict of arrays, "
                          f"a DataFrame or a Dataset, got {type(path_or_arrays).__name__}")
    return _load_data(path_or_arrays, model, sequence, order)


def _shard_paths(paths) -> list:
    paths = list(paths) if isinstance(paths, (list, tuple)) else [paths]
    if not paths:
        raise FabdslError("no data files given")
    bad = [p for p in paths if not isinstance(p, (str, Path))]
    if bad:
        raise FabdslError(f"data shards must be file paths, got {type(bad[0]).__name__}")
    return paths


def fit(model, data, *, criterion: str = "wfic", max_states: int | None = None,
        restarts: int = 3, seed: int = 0, max_iter: int = 300, tol: float = 1e-7,
        moves: bool = True, progress: Callable | bool | None = None, dask=None,
        **options) -> FitResult:
    """Fit by FABPS and select the number of states.

    Parameters
    ----------
    model
        A model file path, an `fd.Model` or a compiled model.
    data
        A data file path, a list of shard paths, a dict of arrays, a `Dataset` or
        `fd.Sequences` (a numpy array is refused: give ``{"observations": array}``).
    criterion
        ``wfic`` (reward-weighted, default), ``fic`` (all weights 1) or ``ml`` (no penalty,
        fixed K: plain EM); or a baseline: ``bic`` (`fabdsl.baselines.fit_bic`) or ``cv``
        (`fabdsl.baselines.fit_cv`), which take the options ``k_range``, ``j_range`` (and
        ``folds``); their K range defaults to 1..`max_states`, and `moves` is ignored.
    max_states
        Start from this many states (default: the model's maximum).
    restarts
        Independent seeded starts; the best final criterion is kept.
    seed
        Seed of every random choice (an integer of at least 0); recorded in the result.
    max_iter
        Iterations of each FAB path at most (a path that reaches it is reported as not
        converged).
    tol
        A path has converged when the criterion changes by at most `tol` times its value
        from one iteration to the next.
    moves
        Delete (and, with ``merge=True``, merge) moves after each converged FAB path
        (spec §4).
    progress
        True: a progress line on stderr (elapsed time, restart r of R, the best criterion
        so far), whose last line is the selected model; or a callable, called with the
        current path state after every iteration; None or False: nothing.
    dask
        A Dask scheduler address or `distributed.Client`: `data` is then one or more .npz
        files (shards of sequences) that the workers read, and the E-step and the M-step's
        sums run beside the data (`fabdsl.engine.backend`); the result equals the local
        fit up to the order of additions. Needs the `dask` extra.
    **options
        The other fields of `fabdsl.engine.options.FitOptions`: ``merge``, ``init``
        (``auto``, ``kmeans``, ``random``), ``jobs`` (processes), ``kernel`` (``auto``,
        ``compiled``, ``numpy``, ``fused``), ``shrink_threshold``, ``screen_iter``,
        ``finalists``, ``screen_min_steps``, ``search_tol``; and the baselines'
        ``k_range``, ``j_range``, ``folds``. An unknown name is a `FabdslError` listing the
        known ones.

    Returns
    -------
    FitResult
        The selected model, its criterion and trace, and the training posterior ``q``
        (None for a fit on a Dask cluster, where it stays with the workers).
    """
    if progress is True:  # a progress line on stderr, ending with the selected model
        from .progress import Progress

        line = Progress(restarts=restarts)
        try:
            result = fit(model, data, criterion=criterion, max_states=max_states,
                         restarts=restarts, seed=seed, max_iter=max_iter, tol=tol, moves=moves,
                         progress=line, dask=dask, **options)
        except BaseException:
            line.close()
            raise
        line.finish(result)
        return result
    if progress is False:
        progress = None
    model = load_model(model)
    if dask is not None:
        if criterion in ("bic", "cv"):
            raise FabdslError(f"criterion {criterion!r} is not available on a Dask cluster; "
                              f"use wfic, fic or ml")
        opts = _options(model, criterion, max_states, restarts, seed, max_iter, tol, moves,
                        options)
        return _fit_on_dask(model, _shard_paths(data), dask, opts, progress)
    data = load_data(data, model)
    if criterion in ("bic", "cv"):
        return _baseline(model, data, criterion, max_states, restarts, seed, max_iter, tol,
                         progress, options)
    opts = _options(model, criterion, max_states, restarts, seed, max_iter, tol, moves, options)
    check_fit_memory(model, data, opts.max_states)  # before any (n, T, K) array exists
    bound = model.bind(data)
    try:
        engine = Engine(bound, opts, progress)
    except ValueError as exc:  # a kernel the model cannot use
        raise FabdslError(f"{model.where}: {exc}") from None
    started = time.perf_counter()
    outcome = run_search(engine)
    log_lik = engine.log_likelihood(outcome.best)
    return _result(model, opts, outcome, log_lik, time.perf_counter() - started, engine,
                   {"source": str(data.source), "n_sequences": data.n_sequences,
                    "n_steps": data.n_steps, "max_length": data.max_length,
                    **({"categories": data.categories} if data.categories else {})},
                   q=engine.posterior_array(outcome.best.q))


def _fit_on_dask(model, paths, address, opts: FitOptions, progress) -> FitResult:
    from .engine import dask_shards

    if opts.jobs > 1:
        raise FabdslError("jobs > 1 with a Dask cluster: the cluster's workers run the "
                          "shards in parallel; leave jobs at 1")
    try:
        client = dask_shards.connect(address)
    except ImportError as exc:
        raise FabdslError(str(exc)) from None
    except OSError as exc:
        raise FabdslError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    owned = client is not address  # connected here from an address: closed here too
    started = time.perf_counter()
    try:
        try:
            backend, counts = dask_shards.open_shards(client, model, paths, opts.kernel)
        except ValueError as exc:  # a family or kernel the shards cannot run
            raise FabdslError(f"{model.where}: {exc}") from None
        engine = Engine(backend.p, opts, progress, backend)
        try:
            outcome = run_search(engine)
            log_lik = engine.log_likelihood(outcome.best)
        finally:
            engine.close()
    finally:
        if owned:
            client.close()
    facts = engine.data.facts
    return _result(model, opts, outcome, log_lik, time.perf_counter() - started, engine,
                   {"source": f"data files {', '.join(map(str, paths))} on Dask",
                    "n_sequences": int(sum(counts)),
                    "n_steps": int(sum(f["n_steps"] for f in facts)),
                    "max_length": int(max(f["max_length"] for f in facts)),
                    "shards": len(paths)},
                   occupancy=outcome.best.q.occupancy)


def _result(model, opts, outcome, log_lik, seconds, engine, data_info, q=None,
            occupancy=None) -> FitResult:
    best = outcome.best
    history = [h for h in best.history if "iteration" in h]
    events = [h for h in best.history if "iteration" not in h]
    return FitResult(
        model=model, criterion=opts.criterion, seed=opts.seed,
        options=dataclasses.asdict(opts), states=best.states, params=best.params, q=q,
        wfic=best.wfic, converged=best.converged, n_iter=len(history), history=history,
        events=events, restarts=outcome.restarts, train_log_likelihood=log_lik,
        seconds=seconds, weights=_weights_info(model, engine), data_info=data_info,
        occupancy_sums=occupancy,
    )


def _baseline(model, data, criterion, max_states, restarts, seed, max_iter, tol, progress,
              options) -> FitResult:
    """A grid-search baseline through `fit`: max_states bounds the default K range."""
    from . import baselines  # imports this module: only when asked for

    options = dict(options)
    k_range = options.pop("k_range", None)
    if k_range is None and max_states is not None:
        k_range = range(1, int(max_states) + 1)
    j_range = options.pop("j_range", None)
    if criterion == "bic":
        return baselines.fit_bic(model, data, k_range, j_range, restarts=restarts, seed=seed,
                                 max_iter=max_iter, tol=tol, progress=progress, **options)
    folds = options.pop("folds", 5)
    return baselines.fit_cv(model, data, k_range, j_range, folds=folds, restarts=restarts,
                            seed=seed, max_iter=max_iter, tol=tol, progress=progress, **options)


def _options(model, criterion, max_states, restarts, seed, max_iter, tol, moves, extra):
    """FitOptions from the keywords; every mistake is a `FabdslError` saying which."""
    known = {f.name for f in dataclasses.fields(FitOptions)}
    unknown = sorted(set(extra) - known)
    if unknown:
        raise FabdslError(f"unknown fit options {unknown}; known: {sorted(known)}")
    if max_states is not None and isinstance(max_states, (int, np.integer)) \
            and max_states > model.n_max:
        raise FabdslError(
            f"max_states {max_states} exceeds the {model.n_max} states the model declares "
            f"(fd.States(max={model.n_max})); raise it there"
        )
    try:
        return FitOptions(criterion=criterion, max_states=max_states, restarts=restarts,
                          seed=int(seed), max_iter=max_iter, tol=tol, moves=moves, **extra)
    except ValueError as exc:
        raise FabdslError(str(exc)) from None


def _weights_info(model, engine: Engine) -> dict:
    w = model.weights
    return {"source": engine.describe_weights(), "transform": w.transform,
            "normalise": w.normalise, "tau": w.tau, "discount": model.discount}


def simulate(model, params: dict | str | Path, n: int, T: int, seed: int = 0,
             record_rewards: bool = False, source: str = "parameters",
             record_propensities: bool = False) -> dict[str, np.ndarray]:
    """Simulate sequences from a model with given parameters (the expert sees the state:
    a_t ~ π_{s_t}).

    Parameters
    ----------
    model
        A model file path, an `fd.Model` or a compiled model.
    params
        The parameters: a dict, or the path of a truth (parameter) or result file.
    n, T
        Sequences and steps per sequence, both at least 1.
    seed
        Seed of every draw (an integer of at least 0).
    record_rewards
        Also return the rewards of the true states under ``rewards`` (a model with a
        reward expression).
    source
        A dict's origin, named in error messages.
    record_propensities
        Also return ``propensities``: the logger's probability (discrete action) or density
        (continuous) π_{s_t}(a_t) of each simulated action at its true state, which
        `fd.evaluate_offline` reads (a model with an action).

    Returns
    -------
    dict of arrays
        The data file's keys: ``observations``, ``actions`` (with an action), ``states``
        (indices into the model's declared values), and ``rewards`` and ``propensities``
        if asked for.
    """
    model = load_model(model)
    if isinstance(params, (str, Path)):
        source = f"parameters file {params}"
        params = read_result(params, what="parameters file")
    if n < 1 or T < 1:
        raise FabdslError(f"simulate needs n >= 1 and T >= 1, got n={n}, T={T}")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise FabdslError(f"seed must be an integer of at least 0, got {seed!r}")
    states, values = params_from_json(model, params, source)
    return _simulate(model, states, values, n, T, np.random.default_rng(seed), record_rewards,
                     record_propensities)


# the estimator lives in its own module; `fabdsl.api.FABPS` stays its name here too
from .estimator import FABPS  # noqa: E402, F401  (imports this module: last)

"""The `FABPS` estimator, in scikit-learn's conventions, and `Sequences`, data that
scikit-learn's model selection can split by sequence.

scikit-learn is not needed: `FABPS` implements the conventions itself (every option an
explicit keyword of ``__init__`` stored unchanged, `get_params` / `set_params`,
``random_state``, fitted attributes ending in ``_``), so that with scikit-learn installed
``sklearn.base.clone``, ``cross_val_score`` and ``GridSearchCV`` work on it.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import numpy as np

from .errors import FabdslError
from .persist import ModelByReference

__all__ = ["FABPS", "Sequences"]


class Sequences:
    """A data set that scikit-learn splits by sequence: ``X[indices]`` is the sequences at
    those indices (sequences are independent, so folds are sets of sequences).

    Parameters
    ----------
    data
        A data file path, a list of shard paths, a dict of arrays or a `Dataset`.
    model
        The model the data are validated against (file path, `fd.Model`, compiled model).

    Attributes
    ----------
    dataset : Dataset
    shape : (n_sequences,)
        What scikit-learn counts samples by.
    """

    def __init__(self, data, model):
        from . import api  # fabdsl.api re-exports this module's FABPS: imported late

        self.model = api.load_model(model)
        self.dataset = api.load_data(data, self.model)

    @classmethod
    def _of(cls, model, dataset) -> Sequences:
        out = cls.__new__(cls)
        out.model, out.dataset = model, dataset
        return out

    @property
    def shape(self) -> tuple[int]:
        return (self.dataset.n_sequences,)

    def __len__(self) -> int:
        return self.dataset.n_sequences

    def __getitem__(self, key) -> Sequences:
        if isinstance(key, tuple):  # scikit-learn indexes arrays as X[indices, ...]
            if len(key) > 1 and not all(k is Ellipsis or k == slice(None) for k in key[1:]):
                raise FabdslError("Sequences are indexed by sequence only: X[indices]")
            key = key[0]
        idx = np.arange(len(self))[key]
        idx = np.atleast_1d(idx)
        if idx.size == 0:
            raise FabdslError("Sequences: an empty selection of sequences")
        label = f"sequences {idx[0]}..{idx[-1]}" if idx.size > 1 else f"sequence {idx[0]}"
        return Sequences._of(self.model, self.dataset.sequences(idx, label))

    def __repr__(self) -> str:
        d = self.dataset
        return f"Sequences({d.n_sequences} sequences, {d.n_steps} steps, {d.source})"


class FABPS(ModelByReference):
    """Estimator-style FABPS: ``FABPS(model, ...).fit(data)``, scikit-learn's conventions.

    Every parameter is stored unchanged by ``__init__``; `fit` checks them (an invalid
    value is a `FabdslError` then). They mean what the keywords of `fd.fit` mean.

    Parameters
    ----------
    model
        A model file path, an `fd.Model` or a compiled model.
    criterion
        ``wfic``, ``fic``, ``ml``, or the baselines ``bic`` and ``cv``.
    max_states
        Start from this many states (None: the model's maximum).
    restarts
        Independent seeded starts; the best final criterion is kept.
    random_state
        The seed of every random choice (an integer of at least 0).
    max_iter, tol
        Iterations per path at most, and the relative change of the criterion at which a
        path has converged.
    moves, merge
        Delete moves (and merge moves) after each converged path.
    shrink_threshold, screen_iter, finalists, screen_min_steps, search_tol, init, jobs, kernel
        The search's and the engine's options (`fd.fit`, docs/python-api.md).
    k_range, j_range, folds
        The grid and the folds of the ``bic`` and ``cv`` baselines (None: their defaults).

    Attributes
    ----------
    result_ : FitResult
    n_states_ : int
    wfic_ : float
    history_ : list of dict
    parameters_ : dict
        ``result_.parameters()``.
    state_values_ : (K,) array
    """

    def __init__(self, model, criterion: str = "wfic", max_states: int | None = None,
                 restarts: int = 3, random_state: int = 0, max_iter: int = 300,
                 tol: float = 1e-7, moves: bool = True, merge: bool = False,
                 shrink_threshold: float = 1e-3, screen_iter: int = 8, finalists: int = 2,
                 screen_min_steps: int = 1000, search_tol: float = 1e-5, init: str = "auto",
                 jobs: int = 1, kernel: str = "auto", k_range=None, j_range=None,
                 folds: int | None = None):
        self.model = model
        self.criterion = criterion
        self.max_states = max_states
        self.restarts = restarts
        self.random_state = random_state
        self.max_iter = max_iter
        self.tol = tol
        self.moves = moves
        self.merge = merge
        self.shrink_threshold = shrink_threshold
        self.screen_iter = screen_iter
        self.finalists = finalists
        self.screen_min_steps = screen_min_steps
        self.search_tol = search_tol
        self.init = init
        self.jobs = jobs
        self.kernel = kernel
        self.k_range = k_range
        self.j_range = j_range
        self.folds = folds

    # ---- scikit-learn's parameter protocol -------------------------------------------------
    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return [p for p in sig.parameters if p != "self"]

    def get_params(self, deep: bool = True) -> dict:
        """The constructor's parameters by name.

        Parameters
        ----------
        deep
            Ignored: no parameter is itself an estimator.

        Returns
        -------
        dict
        """
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params) -> FABPS:
        """Set constructor parameters by name; returns self. An unknown name is a
        `FabdslError` listing the known ones."""
        known = self._param_names()
        for name, value in params.items():
            if name not in known:
                raise FabdslError(f"FABPS has no parameter {name!r}; known: {known}")
            setattr(self, name, value)
        return self

    def __repr__(self) -> str:
        defaults = inspect.signature(type(self).__init__).parameters
        shown = [f"{k}={v!r}" for k, v in self.get_params().items()
                 if k == "model" or v != defaults[k].default]
        return f"FABPS({', '.join(shown)})"

    def __sklearn_tags__(self):
        """scikit-learn's estimator tags (asked for by scikit-learn >= 1.6 only)."""
        from sklearn.utils import Tags, TargetTags

        return Tags(estimator_type=None, target_tags=TargetTags(required=False))

    # ---- fitting ----------------------------------------------------------------------------
    def _fit_options(self) -> dict:
        opts = {name: getattr(self, name) for name in
                ("criterion", "max_states", "restarts", "max_iter", "tol", "moves")}
        opts["seed"] = self.random_state
        if self.criterion in ("bic", "cv"):
            for name in ("k_range", "j_range", "folds"):
                if getattr(self, name) is not None and (name != "folds" or
                                                        self.criterion == "cv"):
                    opts[name] = getattr(self, name)
        else:
            for name in ("k_range", "j_range", "folds"):
                if getattr(self, name) is not None:
                    raise FabdslError(f"FABPS: {name} is an option of the bic and cv "
                                      f"baselines, not of criterion {self.criterion!r}")
            for name in ("merge", "shrink_threshold", "screen_iter", "finalists",
                         "screen_min_steps", "search_tol", "init", "jobs", "kernel"):
                opts[name] = getattr(self, name)
        return opts

    def fit(self, X, y=None, progress: Callable | bool | None = None) -> FABPS:
        """Fit on the sequences `X`; returns self.

        Parameters
        ----------
        X
            A data file path, a dict of arrays, a `Dataset` or `fd.Sequences`.
        y
            Ignored (scikit-learn's signature).
        progress
            As for `fd.fit`: True for a progress line, or a callable.

        Returns
        -------
        FABPS
        """
        from . import api

        result = api.fit(self.model, _data(X), progress=progress, **self._fit_options())
        self._set_result(result)
        return self

    def _set_result(self, result) -> None:
        self.result_ = result
        self.n_states_ = result.n_states
        self.wfic_ = result.wfic
        self.history_ = result.history
        self.parameters_ = result.parameters()
        self.state_values_ = result.state_values

    def _fitted(self):
        if not hasattr(self, "result_"):
            raise FabdslError("This FABPS instance is not fitted yet; call fit(data) first")
        return self.result_

    # ---- using the fit ------------------------------------------------------------------------
    def score(self, X, y=None) -> float:
        """Observed-data log-likelihood of the sequences `X` (as for `fit`) under the
        fitted model; `y` is ignored."""
        return float(np.sum(self.score_samples(X)))

    def score_samples(self, X) -> np.ndarray:
        """log p(sequence) of each sequence of `X`: (n,)."""
        return self._fitted().score_samples(_data(X))

    def predict(self, X) -> np.ndarray:
        """The MAP (Viterbi) state path of each sequence of `X`: (n, T) indices into
        ``state_values_``, -1 past each length."""
        return self._fitted().viterbi(_data(X))[0]

    def predict_proba(self, X) -> np.ndarray:
        """Smoothed state posteriors p(s_t | sequence) of `X`: (n, T, K)."""
        return self._fitted().smooth(_data(X))

    def sample(self, n: int = 1, T: int = 100, random_state: int | None = None) -> dict:
        """Simulate `n` sequences of `T` steps from the fitted model (seed `random_state`,
        default the estimator's): the data file's arrays, ``states`` as indices into
        ``state_values_``."""
        seed = self.random_state if random_state is None else random_state
        return self._fitted().sample(n, T, seed)



def _data(X):
    """What `fd.fit` and the inference take, from an estimator's `X`."""
    return X.dataset if isinstance(X, Sequences) else X

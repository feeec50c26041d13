"""The outcome of a fit: selected model, criterion trace and the result file (spec §7)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .engine.fabps import Engine, FitOptions, PathState
from .errors import FabdslError
from .guards import check_finite_result
from .io.atomic import write_json
from .io.params import params_to_json
from .persist import ModelByReference

FORMAT_VERSION = 1

# The fields that differ between two identical runs: the time taken (top level and per
# grid point of a baseline) and the number of processes, which never changes the result.
# ``reproducible=True`` (``fabdsl fit --reproducible``) leaves them out, so that `cmp`
# can compare two result files.
RUN_DEPENDENT = ("seconds", "options.jobs", "grid[].seconds")


@dataclass
class FitResult(ModelByReference):
    """A fitted model. Read the selection from the attributes; `save` writes the result file.

    Attributes
    ----------
    n_states : int
        Selected number of hidden states K.
    wfic : float
        Final value of the criterion (wFIC, FIC, or the plain ML objective).
    history : list of dict
        One entry per iteration of the kept search path: ``iteration``, ``wfic``,
        ``n_states``, ``stage``; `events` holds the shrinkages and accepted moves.
    grid : list of dict or None
        For the BIC and cross-validation baselines: every grid point's score
        (``n_states``, ``n_components``, ``log_likelihood``, ``n_params``, ``bic``, ...).
    """

    model: object  # CompiledModel
    criterion: str
    seed: int
    options: dict
    states: np.ndarray
    params: dict
    q: np.ndarray | None = field(repr=False)  # None when the posterior stayed on a cluster
    wfic: float
    converged: bool
    n_iter: int
    history: list
    events: list
    restarts: list
    train_log_likelihood: float
    seconds: float
    weights: dict
    data_info: dict
    grid: list | None = None  # baselines (fabdsl.baselines): one entry per (K, J) fitted
    occupancy_sums: np.ndarray | None = field(default=None, repr=False)  # without q

    def __post_init__(self):
        # a non-finite criterion or parameter is a failed fit, never a result (issue 14)
        check_finite_result(self.wfic, self.train_log_likelihood, self.parameters(),
                            self.criterion)

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def state_values(self) -> np.ndarray:
        return self.model.values[self.states]

    @property
    def occupancy(self) -> np.ndarray:
        """(K,) expected steps in each state."""
        return self.q.sum(axis=(0, 1)) if self.q is not None else self.occupancy_sums

    def log_likelihood(self, data=None) -> float:
        """Observed-data log-likelihood of the fitted model.

        Parameters
        ----------
        data
            None (the training data's, as the fit computed it), or a data file path, a list
            of shard paths, a dict of arrays, a `Dataset` or `fd.Sequences`, validated as
            `fd.load_data` does (a numpy array is a `FabdslError`).

        Returns
        -------
        float
            log p(data) under the fitted parameters, unweighted and unpenalised.
        """
        if data is None:
            return self.train_log_likelihood
        from .api import load_data as load  # every kind of data, as fd.load_data takes it

        return model_log_likelihood(self.model, load(data, self.model), self.states,
                                    self.params)

    # ---- inference with the fitted parameters (fabdsl.inference: no FAB factors) ----------
    def decoder(self):
        """A `fabdsl.inference.Decoder` with this fit's parameters."""
        from .inference import Decoder

        return Decoder(self)

    def filter(self, data) -> np.ndarray:
        """Filtered posteriors p(s_t | data up to t) on `data` (a path, dict or
        `Dataset`): (n, T, K), zero past each length. Plain HMM/POMDP inference with the
        fitted parameters, no FAB factors (`fabdsl.inference.Decoder.filter`)."""
        return self.decoder().filter(data)

    def smooth(self, data) -> np.ndarray:
        """Smoothed posteriors p(s_t | the whole sequence) on `data`: (n, T, K), zero past
        each length (`fabdsl.inference.Decoder.smooth`)."""
        return self.decoder().smooth(data)

    def viterbi(self, data) -> tuple[np.ndarray, np.ndarray]:
        """The MAP state path of each sequence of `data` and its log-probability: path
        (n, T) of 0-based indices into `state_values` (-1 past a length), log p(path,
        data) (n,) (`fabdsl.inference.Decoder.viterbi`)."""
        return self.decoder().viterbi(data)

    def score_samples(self, data) -> np.ndarray:
        """log p(data) of each sequence of `data`: (n,), summing to
        ``log_likelihood(data)`` (`fabdsl.inference.Decoder.score_samples`)."""
        return self.decoder().score_samples(data)

    def decode(self, data):
        """Filter, smoother, Viterbi path and scores of `data` at once: a
        `fabdsl.inference.Decoding` (what ``fabdsl decode`` writes)."""
        return self.decoder().decode(data)

    def predict_action(self, data):
        """The deployed agent's next-action distribution at every step of `data`: a
        `fabdsl.inference.ActionForecast` (`fabdsl.inference.Decoder.predict_action`)."""
        return self.decoder().predict_action(data)

    def sample(self, n: int, T: int, seed: int = 0) -> dict:
        """Simulate `n` sequences of `T` steps from the fitted model (seeded by `seed`):
        the data file's arrays, ``states`` as indices into `state_values`."""
        return self.decoder().sample(n, T, seed)


    def parameters(self) -> dict:
        """The fitted parameters as in the result file.

        Returns
        -------
        dict
            ``states`` (one object per state: value, occupancy, each family's free
            parameters), ``transition`` and ``initial`` (docs/file-formats.md).
        """
        return params_to_json(self.model, self.states, self.params, self.occupancy)

    def to_dict(self, reproducible: bool = False) -> dict:
        """The result file's object.

        Parameters
        ----------
        reproducible
            Leave out the fields that differ between identical runs (`RUN_DEPENDENT`).

        Returns
        -------
        dict
            What `save` writes as JSON (non-finite numbers as None).
        """
        out = {
            "format_version": FORMAT_VERSION,
            "fabdsl_version": __version__,
            "model": {"name": self.model.name, "source_hash": self.model.source_hash,
                      "state_values": self.model.values.tolist()},
            "criterion": self.criterion,
            "seed": self.seed,
            "options": self.options,
            "n_states": self.n_states,
            "wfic": self.wfic,
            "log_likelihood": self.train_log_likelihood,
            "converged": self.converged,
            "n_iter": self.n_iter,
            "seconds": self.seconds,
            "weights": self.weights,
            "data": self.data_info,
            **self.parameters(),
            "restarts": self.restarts,
            "events": self.events,
            "history": self.history,
        }
        if self.grid is not None:
            out["grid"] = self.grid
        if reproducible:
            out = _without_run_dependent(out)
        return _finite(out)

    def save(self, path: str | Path, reproducible: bool = False,
             inputs: tuple = ()) -> None:
        """Write the result file atomically.

        Parameters
        ----------
        path
            The result file (.json) to write.
        reproducible
            Leave out the fields that differ between identical runs (`RUN_DEPENDENT`).
        inputs
            ``(description, path)`` of the files the fit read; `path` may not be one of
            them (`fabdsl.io.atomic.check_target`).

        Returns
        -------
        None
        """
        write_json(path, self.to_dict(reproducible), what="result file", inputs=inputs)

    def summary(self) -> str:
        """The text ``fabdsl fit`` prints: the selection, each state's parameters, the
        transition and the accepted moves (and a baseline's grid).

        Returns
        -------
        str
        """
        d = self.data_info
        lines = [
            f"model {self.model.name!r}, criterion {self.criterion}, seed {self.seed}, "
            f"{len(self.restarts)} restart(s); {d['n_sequences']} sequences, "
            f"{d['n_steps']} steps",
            f"selected K = {self.n_states}   {self.criterion} {self.wfic:.2f}   log-likelihood "
            f"{self.train_log_likelihood:.2f}   {self.n_iter} iterations   {self.seconds:.2f} s"
            + ("" if self.converged else "   (not converged: raise --max-iter)"),
        ]
        params = self.parameters()
        lines.append(f"{'state':>6} {'value':>7} {'occupancy':>10}  parameters")
        for k, row in enumerate(params["states"]):
            fams = "  ".join(
                f"{role}: " + " ".join(f"{n}={_fmt(v)}" for n, v in row[role].items())
                for role in ("policy", "observation") if row.get(role)
            )
            lines.append(f"{k + 1:>6} {row['value']:>7g} {row['occupancy']:>10.1f}  {fams}")
        chosen = [row.get("complexity", {}) for row in params["states"]]
        for role in ("policy", "observation"):
            if any(role in c for c in chosen):
                lines.append(f"{role} complexity per state: " + "; ".join(
                    _complexity(c.get(role, {})) for c in chosen))
        trans = params["transition"]
        shown = trans["probs"] if "probs" in trans else trans.get("coef")
        lines.append(f"transition ({trans['family']}): {_fmt(shown)}")
        moves = [e for e in self.events if e.get("event") == "move"]
        if moves:
            lines.append("accepted moves: " + "; ".join(
                f"{m['move']} ({m['wfic_after'] - m['wfic_before']:+.1f})" for m in moves))
        if self.grid:
            lines.extend(_grid_lines(self.grid))
        return "\n".join(lines)


def _without_run_dependent(out: dict) -> dict:
    out = dict(out)
    out.pop("seconds", None)
    out["options"] = {k: v for k, v in out["options"].items() if k != "jobs"}
    if "grid" in out:
        out["grid"] = [{k: v for k, v in row.items() if k != "seconds"} for row in out["grid"]]
    return out


def _grid_lines(grid: list) -> list[str]:
    """The baseline's grid as a table: one row per (K, J) fitted."""
    cols = [c for c in ("n_states", "n_components", "log_likelihood", "n_params", "bic",
                        "cv_log_likelihood", "seconds") if c in grid[0]]
    head = {"n_states": "K", "n_components": "J", "log_likelihood": "log-lik",
            "n_params": "D", "bic": "BIC", "cv_log_likelihood": "held-out log-lik",
            "seconds": "s"}
    out = ["grid: " + "  ".join(f"{head[c]:>{_width(c)}}" for c in cols)]
    for row in grid:
        out.append("      " + "  ".join(
            f"{row[c]:>{_width(c)}.2f}" if isinstance(row[c], float) else f"{row[c]:>{_width(c)}}"
            for c in cols))
    return out


def _width(col: str) -> int:
    return {"n_states": 2, "n_components": 2, "n_params": 4, "seconds": 6}.get(col, 16)


def _fmt(value) -> str:
    if isinstance(value, dict):
        return "{" + " ".join(f"{k}={_fmt(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + " ".join(_fmt(v) for v in value) + "]"
    return f"{value:.4g}"


def _complexity(chosen: dict) -> str:
    if "components" in chosen:
        return f"J={chosen['components']}"
    if "features" in chosen:
        return "features " + (", ".join(chosen["features"]) or "none")
    return "-"


def _finite(obj):
    """JSON has no NaN or infinity: write them as null."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def model_log_likelihood(compiled, data, states, params) -> float:
    """Observed-data log-likelihood of `data` (a `Dataset`) under the given parameters
    (`states` indices into the model's values, `params` the internal arrays): a float."""
    engine = Engine(compiled.bind(data), FitOptions(criterion="ml"))
    return engine.log_likelihood(PathState(np.asarray(states), params, None))


def read_result(path: str | Path, what: str = "result file") -> dict:
    """The JSON object of a result file (or of a parameters file).

    Parameters
    ----------
    path
        The file to read.
    what
        What the file is, in error messages (``"result file"``, ``"parameters file"``).

    Returns
    -------
    dict
        The file's object; its ``states`` must be a non-empty list of objects, one per
        state (else a `FabdslError`: every reader of the file walks that list).
    """
    path = Path(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FabdslError(f"{what} {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FabdslError(f"{what} {path}: not a readable JSON file ({exc})") from None
    if not isinstance(obj, dict) or "states" not in obj:
        raise FabdslError(f"{what} {path}: expected a JSON object with 'states'")
    check_states(obj["states"], f"{what} {path}")
    return obj


def check_states(states, label: str) -> None:
    """Refuse a `states` that is not a non-empty list of objects, one per state: every
    reader of a result walks that list."""
    if not (isinstance(states, list) and states and all(isinstance(s, dict) for s in states)):
        raise FabdslError(f"{label}: 'states' must be a non-empty list of objects, one per "
                          f"state (docs/file-formats.md); got {_shown(states)}")


def _shown(value) -> str:
    """A short description of a JSON value (or of another object), for an error message."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."

"""Keeping a fit: a result rebuilt from its JSON, and pickles that carry a model as its source.

A compiled model holds functions that sympy and numba generated (``_lambdifygenerated``),
which pickle cannot carry. A pickled `FitResult` (or `fabdsl.FABPS`) therefore holds a
*reference* to its model instead: the model file's text with its SHA-256, from which
unpickling compiles the model again (once per process and text) and checks the hash. A
model built in Python rather than read from a file has no text; its reference is the
`fd.Model` declaration itself, which pickles when everything it holds does (a user
family defined in ``__main__`` does not, for example).
"""

from __future__ import annotations

import hashlib
import threading
from pathlib import Path

import numpy as np

from .errors import FabdslError

_REBUILT: dict[str, object] = {}  # source hash -> compiled model, in this process
_lock = threading.Lock()


def model_reference(model) -> tuple:
    """What a pickle holds in place of a compiled model (see the module's notes)."""
    from .compiler.model import CompiledModel

    if not isinstance(model, CompiledModel):
        return ("object", model)  # a path or a declaration: pickled as it is
    if model.source is not None:
        return ("source", model.source, model.where, model.source_hash)
    return ("declaration", model.declaration, model.where)


def rebuild_model(reference):
    """The compiled model of a `model_reference` (compiled once per process and text)."""
    if not isinstance(reference, tuple):  # a pickle from before references: as it was
        return reference
    kind = reference[0]
    if kind == "object":
        return reference[1]
    if kind == "declaration":
        from .compiler.model import compile_model

        return compile_model(reference[1], where=reference[2])
    _, source, where, digest = reference
    actual = hashlib.sha256(source.encode()).hexdigest()  # CompiledModel.source_hash's
    if actual != digest:
        raise FabdslError(f"{where}: the pickled model's source has hash {actual[:12]}, not "
                          f"the recorded {digest[:12]}; the pickle is damaged")
    with _lock:
        if digest not in _REBUILT:
            from .io.modelfile import load_model_source

            _REBUILT[digest] = load_model_source(source, where)
        return _REBUILT[digest]


def load_result(path_or_dict, model, *, what: str = "result"):
    """A `FitResult` from a result file (or its JSON object), for the model it was fitted
    with.

    The result does everything a fresh one does (`summary`, `save`, `log_likelihood`,
    `filter`, `smooth`, `viterbi`, `score_samples`, `predict_action`, `sample`, agents and
    evaluation) except give the training posterior: its ``q`` is None.

    Parameters
    ----------
    path_or_dict
        The path of a result file written by ``fabdsl fit --out`` or `FitResult.save`, or
        the object `FitResult.to_dict` returns.
    model
        The model it was fitted with: a model file path, an `fd.Model` or a compiled
        model. Another model is an error, another version of the same model (its source
        hash differs) a warning.
    what
        Who reads the result with `model`, as the error names it ("the plot's model").

    Returns
    -------
    FitResult
    """
    from .agent import check_fitted_with
    from .api import load_model
    from .io.params import params_from_json
    from .result import FitResult, read_result

    if isinstance(path_or_dict, (str, Path)):
        label = f"result file {path_or_dict}"
        obj = read_result(path_or_dict)
    elif isinstance(path_or_dict, dict):
        label, obj = "result", path_or_dict
        if "states" not in obj:
            raise FabdslError("result: expected a result file's object, with 'states'")
    else:
        raise FabdslError(f"load_result needs a result file path or its dict, got "
                          f"{type(path_or_dict).__name__}")
    missing = [k for k in ("wfic", "log_likelihood", "criterion") if k not in obj]
    if missing:
        raise FabdslError(
            f"{label} is not a result file (no {', '.join(map(repr, missing))}); for a "
            f"parameter file use fd.Decoder(model, path), which decodes with its parameters")
    _check_fields(obj, label)
    compiled = load_model(model)
    check_fitted_with(compiled, obj, label, what)
    states, params = params_from_json(compiled, obj, label)
    rows = obj["states"]
    occupancy = np.array([float(r["occupancy"]) for r in rows])
    history = obj.get("history", [])
    try:
        return FitResult(
            model=compiled, criterion=obj["criterion"], seed=int(obj.get("seed", 0)),
            options=dict(obj.get("options", {})), states=states, params=params, q=None,
            wfic=_number(obj["wfic"]), converged=bool(obj.get("converged", True)),
            n_iter=int(obj.get("n_iter", len(history))), history=history,
            events=obj.get("events", []), restarts=obj.get("restarts", []),
            train_log_likelihood=_number(obj["log_likelihood"]),
            seconds=float(obj.get("seconds") or 0.0), weights=obj.get("weights", {}),
            data_info=obj.get("data", {"source": "?", "n_sequences": 0, "n_steps": 0}),
            grid=obj.get("grid"), occupancy_sums=occupancy)
    except FabdslError as exc:
        raise FabdslError(f"{label}: {exc}") from None


_NUMBER = (int, float, type(None))  # null: a non-finite value, as the writer writes it
# The fields load_result reads besides the parameters, and the JSON types each may take;
# the lists hold objects (one per trace entry, event, restart or grid point)
_FIELDS = {"criterion": (str,), "wfic": _NUMBER, "log_likelihood": _NUMBER, "seed": (int,),
           "options": (dict,), "converged": (bool,), "n_iter": (int,), "seconds": _NUMBER,
           "weights": (dict,), "data": (dict,), "history": (list,), "events": (list,),
           "restarts": (list,), "grid": (list, type(None))}
_JSON_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false",
               dict: "an object", list: "a list of objects", type(None): "null"}


def _check_fields(obj: dict, label: str) -> None:
    """Refuse a field of the wrong JSON type, naming it: the reader would fail on it
    later, with a Python error that names nothing."""
    from .result import _shown, check_states

    def refuse(key, kinds, value):
        names = " or ".join(_JSON_NAMES[k] for k in kinds if k is not int or float not in kinds)
        raise FabdslError(f"{label}: {key!r} must be {names}, got {_shown(value)}")

    for key, kinds in _FIELDS.items():
        if key not in obj:
            continue
        value = obj[key]
        if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
            refuse(key, kinds, value)
        if isinstance(value, list) and not all(isinstance(v, dict) for v in value):
            refuse(key, kinds, value)
    states = obj["states"]
    check_states(states, label)  # read_result checked a file's; a dict comes unchecked
    for k, row in enumerate(states):
        value = row.get("occupancy")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise FabdslError(f"{label}: state {k} needs its 'occupancy', a number; got "
                              f"{_shown(value)}")


def _number(value) -> float:
    """A JSON number (null, as written for a non-finite value, is NaN)."""
    return float("nan") if value is None else float(value)


class ModelByReference:
    """Pickling for an object holding a compiled model as ``self.model``: the model travels
    as its source and hash (`model_reference`) and is rebuilt on unpickling
    (`rebuild_model`), never as generated functions. `FitResult` and `FABPS` use it."""

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["model"] = model_reference(self.model)
        return state

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        state["model"] = rebuild_model(state["model"])
        self.__dict__.update(state)

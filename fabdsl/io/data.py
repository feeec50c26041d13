"""The data file contract (spec §7): loading, validation against a model, padding."""

from __future__ import annotations

import dataclasses
import math
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError, FabdslWarning
from ..guards import check_scale
from .tables import (
    CSV_SUFFIXES,
    arrays_from_table,
    is_dataframe,
    is_table_path,
    key_name,
    place,
    read_table,
)

KNOWN_KEYS = ("actions", "observations", "rewards", "lengths", "states", "features", "seed",
              "propensities")


@dataclass
class Dataset:
    """Logged trajectories, padded to a common length T.

    Attributes
    ----------
    observations : (n, T, width) float, NaN where missing
    actions : (n, T, width) float, or None for a model without actions
    lengths : (n,) int, 1 <= lengths <= T
    rewards : (n, T) float or None
    states : (n, T) int or None (true states of simulated data; never read by fit)
    source : where the data came from, for messages
    features : (n, T, F) float or None: the columns declared with ``model.features``
    categories : table column -> its category labels, in the order of the integers they
        were mapped to (only for a table with strings in a discrete column)
    streams : name -> (n, T, width) float, NaN where missing: the observation streams
        after the first (`model.observation` called again), by their data keys
    propensities : (n, T) float or None: the logger's probability (discrete action) or
        density (continuous) of each logged action; read only by off-policy evaluation
    inputs : name -> (n, T, width) float, finite inside every sequence: the covariate
        columns declared with `model.input`, by their data keys
    """

    observations: np.ndarray
    actions: np.ndarray | None
    lengths: np.ndarray
    rewards: np.ndarray | None = None
    states: np.ndarray | None = None
    source: str = "<arrays>"
    features: np.ndarray | None = None
    categories: dict = dataclasses.field(default_factory=dict)
    streams: dict = dataclasses.field(default_factory=dict)
    propensities: np.ndarray | None = None
    inputs: dict = dataclasses.field(default_factory=dict)

    @property
    def n_sequences(self) -> int:
        return self.observations.shape[0]

    @property
    def max_length(self) -> int:
        return self.observations.shape[1]

    @property
    def mask(self) -> np.ndarray:
        """(n, T) bool: steps inside their sequence."""
        return np.arange(self.max_length)[None, :] < self.lengths[:, None]

    @property
    def n_steps(self) -> int:
        return int(self.lengths.sum())

    def sequences(self, idx: np.ndarray, label: str) -> Dataset:
        """The sequences `idx` (sequences are independent, so a part of the data is rows),
        padded to their own longest; `label` says which part, in messages."""
        idx = np.asarray(idx)
        T = int(self.lengths[idx].max()) if len(idx) else 1

        def rows(a):
            return None if a is None else a[idx, :T]

        return dataclasses.replace(
            self, observations=rows(self.observations), actions=rows(self.actions),
            lengths=self.lengths[idx], rewards=rows(self.rewards), states=rows(self.states),
            features=rows(self.features), source=f"{self.source} ({label})",
            streams={k: rows(v) for k, v in self.streams.items()},
            propensities=rows(self.propensities),
            inputs={k: rows(v) for k, v in self.inputs.items()})


def concatenate(parts: list[Dataset], source: str) -> Dataset:
    """The sequences of several data sets, in order, padded to a common length."""
    T = max(p.max_length for p in parts)

    def stack(key, fill):
        arrays = [getattr(p, key) for p in parts]
        if any(a is None for a in arrays):
            return None
        return np.concatenate([np.pad(a, [(0, 0), (0, T - a.shape[1])] + [(0, 0)] * (a.ndim - 2),
                                      constant_values=fill) for a in arrays])

    categories = {}
    for p in parts:
        for column, labels in p.categories.items():
            if categories.setdefault(column, labels) != labels:
                raise DataError(f"{source}: column {column!r} maps its labels differently "
                                f"in {p.source} ({labels}) than in an earlier shard "
                                f"({categories[column]}); declare the labels in the "
                                f"space, fd.Discrete(n, labels=...)")
    streams = {k: np.concatenate([np.pad(p.streams[k], [(0, 0), (0, T - p.max_length), (0, 0)],
                                         constant_values=np.nan) for p in parts])
               for k in parts[0].streams}
    inputs = {k: np.concatenate([np.pad(p.inputs[k], [(0, 0), (0, T - p.max_length), (0, 0)])
                                 for p in parts])
              for k in parts[0].inputs}
    return Dataset(stack("observations", np.nan), stack("actions", 0.0),
                   np.concatenate([p.lengths for p in parts]), stack("rewards", 0.0),
                   stack("states", 0), source, stack("features", 0.0), categories, streams,
                   stack("propensities", 1.0), inputs)


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an .npz file, read without pickles."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"data file {path}: no such file")
    if path.is_dir():
        raise DataError(f"data file {path} is a folder; expected an .npz file")
    kind = _sniff(path)
    if kind != "zip":
        raise DataError(f"data file {path}: {kind}; expected an .npz archive (np.savez) "
                        f"with the key 'observations'")
    try:
        _check_members(path)
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except DataError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged archive raises any of a dozen types
        raise DataError(
            f"data file {path}: cannot be read as an .npz archive of plain arrays "
            f"({type(exc).__name__}: {exc}); object arrays and pickles are refused"
        ) from None


def _check_members(path: Path) -> None:
    """Read every member's .npy header before any array: a damaged or hostile header must
    not make np.load allocate what it declares (a shape of 10^12 in a 1 kB file)."""
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                raise DataError(f"data file {path}: member {info.filename!r} is not an .npy "
                                f"array; an .npz archive holds only arrays")
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            key = info.filename[:-4]
            if dtype.hasobject:
                raise DataError(f"data file {path}: '{key}' holds Python objects (dtype "
                                f"{dtype}); object arrays and pickles are refused")
            declared = math.prod(shape) * dtype.itemsize
            if declared > info.file_size:
                raise DataError(f"data file {path}: '{key}' declares shape {shape} of "
                                f"{dtype} ({declared} bytes) but holds {info.file_size} "
                                f"bytes; the file is damaged")


def _sniff(path: Path) -> str:
    """'zip' for an .npz archive, else what the file looks like, for the message."""
    try:
        with path.open("rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        raise DataError(f"data file {path}: cannot be read ({exc.strerror or exc})") from None
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return "zip"
    if head.startswith(b"\x93NUMPY"):
        return ("a single .npy array, not an archive: save the arrays by name with "
                "np.savez(path, observations=..., actions=...)")
    if not head:
        return "the file is empty"
    if head.lstrip()[:1] in (b"{", b"["):
        return "this looks like a JSON file (a result or parameters file?)"
    if head.startswith(b"\x80"):
        return "a Python pickle, which is never loaded"
    return f"not an .npz archive (it starts with bytes {head[:4]!r})"


def load_data(path, model, sequence: str | None = None, order: str | None = None) -> Dataset:
    """Read and validate a data file (or a pandas DataFrame) against a declared (or
    compiled) model.

    Parameters
    ----------
    path
        An ``.npz`` file, a table file (``.csv``, ``.tsv``, ``.parquet``) or a DataFrame.
    model
        The declaration or compiled model the data must fit.
    sequence, order
        For a table: the column of sequence ids (None: one sequence) and the column that
        orders the steps within a sequence (None: the rows' order). Long format: one row
        per step (`fabdsl.io.tables`).
    """
    if is_dataframe(path):
        return dataset_from_table(model, path, sequence, order, "data frame")
    if is_table_path(path):
        first_line = 2 if Path(path).suffix.lower() in CSV_SUFFIXES else None  # the header
        return dataset_from_table(model, read_table(path), sequence, order,
                                  f"data file {path}", first_line)
    for flag, value in (("sequence", sequence), ("order", order)):
        if value is not None:
            raise DataError(f"data file {path}: the {flag} column {value!r} applies to a "
                            f"table (.csv, .tsv, .parquet or a DataFrame); an .npz file holds "
                            f"padded (n, T) arrays")
    return dataset_from_arrays(model, read_npz(path), source=f"data file {path}")


def dataset_from_table(model, df, sequence: str | None, order: str | None,
                       source: str, first_line: int | None = None) -> Dataset:
    """Validate a long table (one row per step) against `model`: its columns are matched
    to the declared names, and the result obeys every rule of the .npz contract."""
    decl = getattr(model, "declaration", model)
    table = arrays_from_table(df, decl, sequence, order, source, first_line)
    if table.ignored:
        warnings.warn(f"{source}: ignoring column(s) {', '.join(map(repr, table.ignored))}; "
                      f"the model reads {_read_columns(table)}", FabdslWarning, stacklevel=3)
    data = dataset_from_arrays(model, table.arrays, source=table.source)
    data.categories = table.categories
    return data


def _read_columns(table) -> str:
    cols = [c for cols in table.source.columns.values() for c in cols]
    return ", ".join(map(repr, cols)) or "no column"


def dataset_from_arrays(model, arrays: dict, source: str = "data") -> Dataset:
    """Validate arrays (keys of the data contract) against `model` and pad them."""
    decl = getattr(model, "declaration", model)
    obs_var = decl.variables.get("observation")
    act_var = decl.variables.get("action")
    if "observations" not in arrays:
        raise DataError(f"{source}: key 'observations' is missing; found {sorted(arrays)}")
    declared_keys = {v.key for v in [*getattr(decl, "streams", []), *getattr(decl, "inputs", [])]}
    unknown = sorted(set(arrays) - set(KNOWN_KEYS) - declared_keys)
    if unknown:
        warnings.warn(f"{source}: ignoring unknown key(s) {', '.join(map(repr, unknown))}; the "
                      f"data contract reads {', '.join(KNOWN_KEYS)}", FabdslWarning, stacklevel=2)
    obs = _as_steps(arrays["observations"], obs_var.space, source, "observations")
    n, T = obs.shape[:2]
    if n < 1 or T < 1:
        raise DataError(f"{source}: 'observations' holds no steps (shape {obs.shape})")
    lengths = _lengths(arrays.get("lengths"), n, T, source)
    mask = np.arange(T)[None, :] < lengths[:, None]
    _check_finite_or_nan(obs, mask, source, "observations")
    check_scale(obs, mask, source, "observations")
    if obs_var.space.discrete:
        _check_categories(obs, mask, obs_var.space.n, source, "observations", allow_nan=True)

    actions = None
    if act_var is not None:
        actions = _finite_steps(arrays, "actions", act_var.space, (n, T), mask, source,
                                "an action space")
        if act_var.space.discrete:
            _check_categories(actions, mask, act_var.space.n, source, "actions", allow_nan=False)
        actions = np.where(mask[..., None], actions, 0.0)

    rewards = arrays.get("rewards")
    if rewards is not None:
        rewards = np.asarray(rewards, dtype=float)
        if rewards.shape != (n, T):
            raise DataError(f"{source}: 'rewards' needs shape {(n, T)}, got {rewards.shape}")
        bad = ~np.isfinite(rewards) & mask
        if bad.any():
            i, t = np.argwhere(bad)[0]
            raise DataError(f"{source}: {key_name(source, 'rewards')} is not finite at "
                            f"{place(source, i, t)}")
        check_scale(rewards[..., None], mask, source, "rewards")
        rewards = np.where(mask, rewards, 0.0)
    elif decl.reward_spec == "recorded":
        raise DataError(
            f"{source}: the model reads recorded rewards, but key 'rewards' is missing"
        )

    states = arrays.get("states")
    if states is not None:
        states = np.asarray(states)
        if states.shape != (n, T):
            raise DataError(f"{source}: 'states' needs shape {(n, T)}, got {states.shape}")
    features = _features(arrays, decl.variables.get("features"), n, T, mask, source)
    streams = {var.key: _stream(arrays, var, (n, T), mask, source)
               for var in getattr(decl, "streams", [])}
    _check_domain(obs, mask, obs_var, source, "observations")
    if actions is not None:
        _check_domain(actions, mask, act_var, source, "actions")
    for var in getattr(decl, "streams", []):
        _check_domain(streams[var.key], mask, var, source, var.key)
    inputs = {}
    for var in getattr(decl, "inputs", []):
        inputs[var.key] = np.where(
            mask[..., None],
            _finite_steps(arrays, var.key, var.space, (n, T), mask, source,
                          f"the input {var.key!r} ({var.space.describe()})"), 0.0)
        if var.space.discrete:
            _check_categories(inputs[var.key], mask, var.space.n, source, var.key,
                              allow_nan=False)
    propensities = _propensities(arrays, act_var, (n, T), mask, source)
    obs = np.where(mask[..., None], obs, np.nan)
    return Dataset(obs, actions, lengths, rewards, states, source, features, streams=streams,
                   propensities=propensities, inputs=inputs)


def _propensities(arrays, act_var, shape, mask, source) -> np.ndarray | None:
    """The logger's probability or density of each logged action: finite and > 0 inside
    every sequence, and at most 1 for a discrete action (a probability)."""
    props = arrays.get("propensities")
    if props is None:
        return None
    key = key_name(source, "propensities")
    if act_var is None:
        raise DataError(f"{source}: {key} given, but the model declares no action")
    props = np.asarray(props, dtype=float)
    if props.shape != shape:
        raise DataError(f"{source}: {key} needs shape {shape} (one value per logged action), "
                        f"got {props.shape}")
    discrete = act_var.space.discrete
    checks = [(~np.isfinite(props), "is not finite (NaN or infinite)"),
              (props <= 0, "is not positive: a logged action must have had a positive "
                           "probability (or density) under the logger")]
    if discrete:
        checks.append((props > 1, "is above 1, but the action is discrete: a propensity is "
                                  "the probability of the logged action"))
    for bad, why in checks:
        bad = bad & mask
        if bad.any():
            i, t = np.argwhere(bad)[0]
            raise DataError(f"{source}: {key} {why}: {float(props[i, t])} at "
                            f"{place(source, i, t)}")
    return np.where(mask, props, 1.0)


def _stream(arrays, var, shape, mask, source) -> np.ndarray:
    """A further observation stream: the rules of 'observations' (NaN is missing)."""
    key = var.key
    if key not in arrays:
        raise DataError(f"{source}: key '{key}' is missing, but the model declares the "
                        f"observation stream {key!r} ({var.space.describe()}); found "
                        f"{sorted(arrays)}")
    out = _as_steps(arrays[key], var.space, source, key)
    if out.shape[:2] != shape:
        raise DataError(f"{source}: '{key}' has shape {np.shape(arrays[key])} but "
                        f"'observations' has {np.shape(arrays['observations'])}; both need "
                        f"(n, T, ...) with the same n and T")
    _check_finite_or_nan(out, mask, source, key)
    check_scale(out, mask, source, key)
    if var.space.discrete:
        _check_categories(out, mask, var.space.n, source, key, allow_nan=True)
    return np.where(mask[..., None], out, np.nan)


def _features(arrays, var, n, T, mask, source):
    """The declared feature columns, finite inside every sequence; None if not declared."""
    if var is None:
        return None
    feats = _finite_steps(arrays, "features", var.space, (n, T), mask, source,
                          f"feature columns ({var.space.describe()})")
    return np.where(mask[..., None], feats, 0.0)


def _finite_steps(arrays, key, space, shape, mask, source, declared: str) -> np.ndarray:
    """arrays[key] as (n, T, width), finite inside every sequence; `declared` says what in
    the model needs the key."""
    if key not in arrays:
        raise DataError(f"{source}: key '{key}' is missing, but the model declares {declared}; "
                        f"found {sorted(arrays)}")
    out = _as_steps(arrays[key], space, source, key)
    if out.shape[:2] != shape:
        raise DataError(
            f"{source}: '{key}' has shape {arrays[key].shape} but 'observations' has "
            f"{arrays['observations'].shape}; both need (n, T, ...) with the same n and T"
        )
    bad = ~np.isfinite(out).all(axis=-1) & mask
    if bad.any():
        i, t = np.argwhere(bad)[0]
        raise DataError(f"{source}: {key_name(source, key)} has NaN or infinity at "
                        f"{place(source, i, t)} ({int(bad.sum())} such steps); {key} must "
                        f"be finite")
    check_scale(out, mask, source, key)
    return out


def _as_steps(arr, space, source, key) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.kind not in "biuf":
        raise DataError(f"{source}: '{key}' must hold numbers, got dtype {arr.dtype}")
    arr = arr.astype(float)
    width = space.width
    if arr.ndim == 2 and space.dim is None:
        return arr[..., None]
    if arr.ndim == 3 and arr.shape[2] == width:
        return arr
    want = "(n, T)" if space.dim is None else f"(n, T, {width})"
    raise DataError(
        f"{source}: '{key}' has shape {arr.shape}, expected {want} for the declared "
        f"{space.describe()} space"
    )


def _lengths(lengths, n, T, source) -> np.ndarray:
    if lengths is None:
        return np.full(n, T, dtype=np.int64)
    lengths = np.asarray(lengths)
    if lengths.shape != (n,) or lengths.dtype.kind not in "iu":
        raise DataError(
            f"{source}: 'lengths' must be {n} integers, one per sequence, got shape "
            f"{lengths.shape} of dtype {lengths.dtype}"
        )
    bad = np.nonzero((lengths < 1) | (lengths > T))[0]
    if bad.size:
        i = bad[0]
        raise DataError(
            f"{source}: 'lengths' of sequence {i} is {lengths[i]}, expected 1 to T = {T}"
        )
    return lengths.astype(np.int64)


def _check_finite_or_nan(arr, mask, source, key):
    bad = np.isinf(arr).any(axis=-1) & mask
    if bad.any():
        i, t = np.argwhere(bad)[0]
        raise DataError(
            f"{source}: {key_name(source, key)} is infinite at {place(source, i, t)}; use "
            f"NaN for a missing value"
        )


def _check_categories(arr, mask, n_categories, source, key, allow_nan):
    vals = arr[..., 0]
    present = mask & ~np.isnan(vals) if allow_nan else mask
    bad = present & ((vals != np.round(vals)) | (vals < 0) | (vals >= n_categories))
    if bad.any():
        i, t = np.argwhere(bad)[0]
        raise DataError(
            f"{source}: {key_name(source, key)} at {place(source, i, t)} is "
            f"{vals[i, t]:g}; the declared "
            f"space is discrete with categories 0 to {n_categories - 1}"
        )


DOMAINS = {"positive": ("positive", lambda v: v > 0),
           "counts": ("counts 0, 1, 2, ...", lambda v: (v >= 0) & (v == np.round(v))),
           "binary": ("0 or 1", lambda v: (v == 0) | (v == 1))}


def _check_domain(arr, mask, var, source, key):
    """Values outside the declared family's domain (a Poisson's counts, say), where the
    density is zero or undefined: an error naming the step, not a NaN fit."""
    domain = getattr(getattr(var, "family", None), "domain", None)
    if domain not in DOMAINS:
        return
    what, ok = DOMAINS[domain]
    with np.errstate(invalid="ignore"):
        bad = ~ok(arr).all(axis=-1) & ~np.isnan(arr).any(axis=-1) & mask
    if bad.any():
        i, t = np.argwhere(bad)[0]
        value = arr[i, t][~ok(arr[i, t])][0]
        raise DataError(f"{source}: {key_name(source, key)} at {place(source, i, t)} is "
                        f"{value:g}; the declared {var.family.name} family needs {what} "
                        f"({int(bad.sum())} such steps)")

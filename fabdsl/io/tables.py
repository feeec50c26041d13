"""Logs as tables: CSV, Parquet and pandas DataFrames in long format (one row per step).

A table holds one row per step, a sequence-id column and an order column saying which
sequence a row belongs to and where in it. Its other columns are matched by name to the
model's declared variables (`column_names`), and the table becomes the arrays of the
`.npz` data contract (`arrays_from_table`), so every rule of `fabdsl.io.data` applies.

pandas (and pyarrow for Parquet) are the optional extra ``tables``: this module imports
them only when a table is read, and names the extra when they are missing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError, one_line

CSV_SUFFIXES = (".csv", ".tsv")
PARQUET_SUFFIXES = (".parquet", ".pq")
TABLE_SUFFIXES = CSV_SUFFIXES + PARQUET_SUFFIXES
REWARD_COLUMNS = ("reward", "rewards")
STATE_COLUMNS = ("state", "states")
# the logger's probability (or density) of each logged action, for off-policy evaluation
PROPENSITY_COLUMNS = ("propensity", "propensities")
EXTRA = "pip install 'fabdsl[tables]'"


def is_table_path(path) -> bool:
    """Whether `path` names a table file (by its suffix)."""
    return isinstance(path, (str, Path)) and Path(path).suffix.lower() in TABLE_SUFFIXES


def is_dataframe(obj) -> bool:
    """A pandas DataFrame, recognised without importing pandas."""
    return any(c.__name__ == "DataFrame" and c.__module__.startswith("pandas")
               for c in type(obj).__mro__)


def _pandas(what: str):
    try:
        import pandas
    except ImportError:
        raise DataError(f"{what}: reading a table needs pandas, which is not installed; "
                        f"{EXTRA}") from None
    return pandas


def read_table(path: str | Path):
    """The DataFrame of a CSV (comma; tab for .tsv) or Parquet file."""
    path = Path(path)
    what = f"data file {path}"
    if not path.exists():
        raise DataError(f"{what}: no such file")
    if path.is_dir():
        raise DataError(f"{what} is a folder; expected a table file")
    pd = _pandas(what)
    suffix = path.suffix.lower()
    try:
        if suffix in PARQUET_SUFFIXES:
            try:
                import pyarrow  # noqa: F401 - pandas' Parquet engine
            except ImportError:
                raise DataError(f"{what}: reading Parquet needs pyarrow, which is not "
                                f"installed; {EXTRA}") from None
            return pd.read_parquet(path)
        return pd.read_csv(path, sep="\t" if suffix == ".tsv" else ",")
    except DataError:
        raise
    except pd.errors.EmptyDataError:
        raise DataError(f"{what}: the file is empty; expected a header row of column "
                        f"names and one row per step") from None
    except Exception as exc:  # noqa: BLE001 - parsers raise many types on a damaged file
        kind = "Parquet" if suffix in PARQUET_SUFFIXES else "CSV"
        # one line: pandas' C parser ends its text with a line break
        raise DataError(f"{what}: cannot be read as a {kind} table "
                        f"({type(exc).__name__}: {one_line(str(exc))})") from None


@dataclass
class TableLayout:
    """Where a table's rows went: sequence ids in order, and each (sequence, step)'s row."""

    sequence: str | None
    ids: list = field(default_factory=list)
    rows: np.ndarray | None = None  # (n, T) row number of the table (-1 for padding)
    first_line: int | None = None  # the file line of row 0 (a CSV's: 2, after the header)

    def at(self, i: int, t: int) -> str:
        """A place in the padded arrays, named as the table names it."""
        seq = f"sequence {i}" if self.sequence is None else f"sequence {self.ids[i]!r}"
        return f"{seq}, step {t} ({self.row(int(self.rows[i, t]))})"

    def row(self, r: int) -> str:
        return f"table row {r}" + ("" if self.first_line is None else
                                   f", line {r + self.first_line}")


class TableSource(str):
    """A data source label that also names places and keys as the table does (`place`,
    `key_name`): the contract's checks then point at sequence ids, rows and columns."""

    layout: TableLayout
    columns: dict

    def __new__(cls, text: str, layout: TableLayout, columns: dict):
        obj = super().__new__(cls, text)
        obj.layout, obj.columns = layout, columns
        return obj


def place(source, i: int, t: int) -> str:
    """'sequence i, step t', or for a table its sequence id and row as well."""
    if isinstance(source, TableSource):
        return source.layout.at(i, t)
    return f"sequence {i}, step {t}"


def key_name(source, key: str) -> str:
    """'key' of an .npz file, or the table column(s) the key was read from."""
    if isinstance(source, TableSource) and key in source.columns:
        cols = source.columns[key]
        return f"column {cols[0]!r}" if len(cols) == 1 else f"columns {_names(cols)}"
    return f"'{key}'"


def column_names(decl) -> dict[str, list[str]]:
    """Data-contract key -> the table columns it is read from, in order.

    A scalar variable is the column of its declared name (``o``), a vector one the columns
    of its symbols (``o0``, ``o1``, ...)."""
    out = {}
    for var in decl.declared():
        out[var.key] = [str(s) for s in var.symbols]
    return out


@dataclass
class Table:
    """A long table turned into the data contract's arrays."""

    arrays: dict  # key -> (n, T[, d]) array, as in an .npz file, with 'lengths'
    categories: dict  # column -> its labels, in the order of the numbers they became
    source: TableSource  # names sequence ids and table rows in messages
    ignored: list  # columns no declaration reads


def arrays_from_table(df, decl, sequence: str | None, order: str | None,
                      source: str, first_line: int | None = None) -> Table:
    """The data-contract arrays of a long table, with its categorical mappings and a
    source label that names sequence ids and table rows in messages.

    Parameters
    ----------
    df
        One row per step.
    decl
        The model declaration (its variables give the column names).
    sequence, order
        The sequence-id column (None: the whole table is one sequence) and the column
        that orders steps within a sequence (None: the rows' order).
    source
        Where the table came from, for messages.
    first_line
        The file line of the table's row 0 (2 for a CSV with its header), for messages.
    """
    layout = TableLayout(sequence, first_line=first_line)
    columns = _check_columns(df, decl, sequence, order, source)
    if len(df) == 0:
        raise DataError(f"{source}: the table has no rows")
    seq_codes, layout.ids = _sequence_codes(df, sequence, source, layout)
    steps = _steps(df, order, seq_codes, layout, source)
    lengths = np.bincount(seq_codes, minlength=len(layout.ids))
    n, T = len(layout.ids), int(lengths.max())
    layout.rows = np.full((n, T), -1, dtype=np.int64)
    layout.rows[seq_codes, steps] = np.arange(len(df))
    wanted = column_names(decl)
    label = TableSource(source, layout, dict(wanted))

    arrays, categories = {}, {}
    for var in decl.declared():
        block = np.stack([_numeric(df[c], var.space, c, categories, label)
                          for c in wanted[var.key]], axis=-1)
        block = _pad(block, seq_codes, steps, (n, T))
        arrays[var.key] = block[..., 0] if var.space.dim is None else block
    for key, names in (("rewards", REWARD_COLUMNS), ("states", STATE_COLUMNS),
                       ("propensities", PROPENSITY_COLUMNS)):
        col = next((c for c in names if c in columns), None)
        if col is not None:
            label.columns[key] = [col]
            arrays[key] = _pad(_numbers(df[col], col, label, "numbers"), seq_codes, steps,
                               (n, T))
    arrays["lengths"] = lengths.astype(np.int64)
    used = {c for cols in wanted.values() for c in cols} | set(REWARD_COLUMNS) | \
        set(STATE_COLUMNS) | set(PROPENSITY_COLUMNS) | {sequence, order}
    return Table(arrays, categories, label, [c for c in columns if c not in used])


def _check_columns(df, decl, sequence, order, source) -> list[str]:
    """The table's column names, once each, with the sequence, order and declared ones."""
    columns = [str(c) for c in df.columns]
    dup = sorted({c for c in columns if columns.count(c) > 1})
    if dup:
        raise DataError(f"{source}: column name(s) {_names(dup)} appear more than once")
    for flag, name in (("sequence", sequence), ("order", order)):
        if name is not None and name not in columns:
            raise DataError(f"{source}: the {flag} column {name!r} is missing; the table "
                            f"has columns {columns}")
    if sequence is not None and sequence == order:
        raise DataError(f"{source}: the sequence and order columns are both {sequence!r}")
    wanted = column_names(decl)
    for var in decl.declared():
        absent = [c for c in wanted[var.key] if c not in columns]
        if absent:
            raise DataError(f"{source}: column(s) {_names(absent)} missing: the model "
                            f"declares the {var.role} {var.space.describe()} as "
                            f"{_names(wanted[var.key])}; the table has columns {columns}")
    return columns


def _names(cols) -> str:
    return ", ".join(repr(c) for c in cols)


def _first(flags) -> int:
    return int(np.flatnonzero(np.asarray(flags))[0])


def _sequence_codes(df, sequence, source, layout) -> tuple[np.ndarray, list]:
    """(rows,) sequence number of each row, the ids sorted, and the ids."""
    if sequence is None:
        return np.zeros(len(df), dtype=np.int64), [None]
    import pandas as pd

    col = df[sequence]
    if col.isna().any():
        raise DataError(f"{source}: the sequence column {sequence!r} is empty at "
                        f"{layout.row(_first(col.isna()))}; every row needs a sequence id")
    try:
        codes, uniques = pd.factorize(col, sort=True)  # a shuffled table: the same data set
    except TypeError:  # ids of mixed types (numbers and strings): first appearance
        codes, uniques = pd.factorize(col, sort=False)
    return codes.astype(np.int64), [_plain(u) for u in uniques]


def _plain(value):
    """A numpy scalar as a plain Python value (for messages and JSON)."""
    return value.item() if hasattr(value, "item") else value


def _steps(df, order, seq_codes, layout, source) -> np.ndarray:
    """(rows,) position of each row inside its sequence: by `order`, else by row."""
    n_rows = len(df)
    key = np.arange(n_rows)
    if order is not None:
        col = df[order]
        if col.isna().any():
            raise DataError(f"{source}: the order column {order!r} is empty at "
                            f"{layout.row(_first(col.isna()))}; every row needs its place "
                            f"in the sequence")
        key = col.to_numpy()
        if key.dtype.kind not in "biufmM":
            raise DataError(f"{source}: the order column {order!r} must hold numbers or "
                            f"dates, got values such as {_plain(key[0])!r}")
    by = np.lexsort((key, seq_codes))  # rows sorted by sequence, then order
    sorted_codes = seq_codes[by]
    starts = np.searchsorted(sorted_codes, np.arange(len(layout.ids)))
    steps = np.empty(n_rows, dtype=np.int64)
    steps[by] = np.arange(n_rows) - starts[sorted_codes]
    sorted_key = key[by]
    same = (sorted_codes[1:] == sorted_codes[:-1]) & (sorted_key[1:] == sorted_key[:-1])
    if same.any():
        j = _first(same)
        r1, r2 = sorted(int(r) for r in (by[j], by[j + 1]))
        seq = "" if layout.sequence is None else \
            f" (sequence {layout.ids[sorted_codes[j]]!r})"
        raise DataError(f"{source}: {layout.row(r1)} and {layout.row(r2)}{seq} have the "
                        f"same {order!r} = {_plain(sorted_key[j])!r}; the order column "
                        f"must be distinct within a sequence")
    return steps


def _pad(values: np.ndarray, seq_codes, steps, shape) -> np.ndarray:
    """Rows into (n, T, ...) arrays; padding is NaN (the contract ignores it)."""
    out = np.full(shape + values.shape[1:], np.nan)
    out[seq_codes, steps] = values
    return out


def _numbers(col, name, label, expected: str) -> np.ndarray:
    """A column of numbers (empty cells NaN) as floats; else an error naming a row."""
    values = col.to_numpy()
    if values.dtype.kind in "biuf":
        return values.astype(float)
    import pandas as pd

    as_num = pd.to_numeric(col, errors="coerce")
    bad = as_num.isna() & col.notna()
    if not bad.any():  # numbers held as objects, or an all-empty column
        return as_num.to_numpy(dtype=float)
    r = _first(bad)
    raise DataError(f"{label}: column {name!r} must hold {expected}; "
                    f"{label.layout.row(r)} holds {_plain(col.iloc[r])!r}")


def _numeric(col, space, name, categories, label) -> np.ndarray:
    """A variable's column as floats; strings of a discrete space become their category
    numbers, recorded in `categories` (column -> labels in the order of their numbers)."""
    values = col.to_numpy()
    if values.dtype.kind in "biuf":
        return values.astype(float)
    if not space.discrete:
        return _numbers(col, name, label, f"numbers (it is declared {space.describe()})")
    import pandas as pd

    labels = _labels(col, space, name, label)
    present = col.notna().to_numpy()
    codes = pd.Index(labels).get_indexer(col.astype(str))  # -1: not a label
    unknown = present & (codes < 0)
    if unknown.any():
        r = _first(unknown)
        raise DataError(f"{label}: column {name!r} holds {str(col.iloc[r])!r} at "
                        f"{label.layout.row(r)}, which is not one of its categories {labels}")
    categories[name] = labels
    return np.where(present, codes, np.nan).astype(float)


def _labels(col, space, name, label) -> list[str]:
    """The category labels of a discrete column, in the order of their numbers: those the
    space declares, else a pandas categorical's, else the distinct strings sorted."""
    declared = getattr(space, "labels", None)
    if declared is not None:
        return [str(v) for v in declared]
    dtype = col.dtype
    if getattr(dtype, "name", "") == "category":
        labels = [str(v) for v in dtype.categories]
    else:
        labels = sorted(col.dropna().astype(str).unique().tolist())
    if len(labels) > space.n:
        raise DataError(f"{label}: column {name!r} holds {len(labels)} distinct labels "
                        f"{labels[:8]}{' ...' if len(labels) > 8 else ''}, more than the "
                        f"{space.n} categories of the declared {space.describe()} space")
    return labels

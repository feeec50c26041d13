"""Guards that refuse work which cannot end well, before it starts or before it is reported:

- `check_scale`: data values whose squares would overflow (the sufficient statistics of
  every family are sums of squares and products), refused at load time naming the file,
  key, sequence and step;
- `check_finite_result`: a fit whose criterion, log-likelihood or parameters are not
  finite is an error, never a result;
- `check_fit_memory`, `check_simulate_memory`: the largest arrays estimated from K, n and
  T before they are allocated, refused with the figure and the option that lowers it.
"""

from __future__ import annotations

import math
import os

import numpy as np

from .errors import DataError, FabdslError

# Largest magnitude accepted in the data. Squares stay below 1e200 and sums of squares over
# 10^100 steps stay finite, so no statistic of a finite value overflows; 1e300, the value
# that gave `wfic nan`, is refused. Data on larger scales must be rescaled first.
MAX_ABS_VALUE = 1e100

# The fit's peak memory in (n, T, K) float64 arrays, in (M, K, K) arrays (M: the
# transition's tables, one per action for Tabular(by_action)) and in (n, K, K) arrays (one
# step of pairwise sums per sequence: NearestRank's rank patterns, the numpy kernel's xi);
# upper bounds read off the engine (emissions of two families, q, alpha, beta, the
# initial noise).
STEP_STATE_ARRAYS = 8
STATE_STATE_ARRAYS = 6
SEQUENCE_PAIR_ARRAYS = 2


def check_scale(values: np.ndarray, mask: np.ndarray, source: str, key: str) -> None:
    """Refuse |value| > MAX_ABS_VALUE inside the sequences (NaN, a missing value, passes).

    `values` is (n, T, width) and `mask` (n, T): the steps inside their sequence."""
    with np.errstate(invalid="ignore"):
        big = (np.abs(values) > MAX_ABS_VALUE).any(axis=-1) & mask
    if big.any():
        from .io.tables import key_name, place

        i, t = np.argwhere(big)[0]
        worst = np.nanmax(np.abs(values[i, t]))
        raise DataError(
            f"{source}: {key_name(source, key)} at {place(source, i, t)} is {worst:.3g} in "
            f"magnitude "
            f"({int(big.sum())} such steps); values beyond {MAX_ABS_VALUE:.0e} overflow "
            f"when squared and summed: rescale the data (divide by a constant)"
        )


def check_finite_result(wfic, log_likelihood, parameters: dict, criterion: str) -> None:
    """A fit that ended with a non-finite criterion, log-likelihood or parameter failed."""
    bad = []
    if not _finite_number(wfic):
        bad.append(f"the criterion ({criterion} = {wfic})")
    if not _finite_number(log_likelihood):
        bad.append(f"the log-likelihood ({log_likelihood})")
    where = _non_finite_entry(parameters)
    if where is not None:
        bad.append(f"the parameter {where}")
    if bad:
        raise FabdslError(
            f"the fit did not produce finite numbers: {' and '.join(bad)} is not finite; "
            f"nothing was written. Rescale the data, or fix the model's free parameters "
            f"that can degenerate (a scale going to 0)"
        )


def _finite_number(x) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def _non_finite_entry(obj, path: str = "") -> str | None:
    """The JSON path of the first non-finite number in `obj`, or None."""
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = enumerate(obj)
    elif isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc" and not np.isfinite(obj).all():
            idx = tuple(int(j) for j in np.argwhere(~np.isfinite(obj))[0])
            return f"{path}{list(idx)}"
        return None
    elif isinstance(obj, (float, np.floating)):
        return None if math.isfinite(obj) else path or "value"
    else:
        return None
    for key, value in items:
        found = _non_finite_entry(value, f"{path}[{key!r}]" if path else str(key))
        if found is not None:
            return found
    return None


def memory_limit() -> int:
    """Bytes a run may plan to use: ``$FABDSL_MEMORY_LIMIT`` (bytes, or with a K, M, G or T
    suffix), else the machine's physical memory."""
    text = os.environ.get("FABDSL_MEMORY_LIMIT", "").strip()
    if text:
        scale = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}.get(text[-1].upper(), 1)
        digits = text[:-1] if scale > 1 else text
        try:
            return int(float(digits) * scale)
        except ValueError:
            raise FabdslError(f"FABDSL_MEMORY_LIMIT={text!r}: expected bytes, e.g. 8G") \
                from None
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not POSIX: no refusal
        return 2**62


def fit_bytes(n: int, T: int, K: int, tables: int = 1) -> int:
    """Estimated peak bytes of a fit with K states on n sequences padded to T steps."""
    return 8 * (STEP_STATE_ARRAYS * n * T * K + STATE_STATE_ARRAYS * tables * K * K
                + SEQUENCE_PAIR_ARRAYS * n * K * K)


def check_fit_memory(model, data, max_states: int | None = None) -> None:
    """Refuse a fit whose largest arrays would not fit in memory, before allocating them."""
    K = int(max_states) if max_states is not None else int(model.n_max)
    n, T = data.observations.shape[:2]
    tables = _transition_tables(model)
    need = fit_bytes(n, T, K, tables)
    limit = memory_limit()
    if need > limit:
        raise FabdslError(
            f"a fit with K = {K} states on {n} sequences padded to {T} steps needs about "
            f"{_size(need)} (arrays of {n} x {T} x {K} and {n} x {K} x {K}), more than "
            f"the {_size(limit)} available; start from fewer states with --max-states "
            f"(fd.States(max=...) in the model) or fit fewer or shorter sequences"
        )


def _transition_tables(model) -> int:
    try:
        return max(1, int(getattr(model.transition_piece(), "n_actions", 1) or 1))
    except Exception:  # the estimate is a bound; a transition without tables counts one
        return 1


def check_simulate_memory(model, n: int, T: int) -> None:
    """Refuse a simulation whose arrays would not fit in memory, before allocating them."""
    width = sum(f.variable.space.width for f in model.families)
    # draws of every family, the states, the rewards, and the .npz written from memory
    need = 3 * 8 * n * T * (width + 2)
    limit = memory_limit()
    if need > limit:
        raise FabdslError(
            f"simulating {n} sequences of {T} steps needs about {_size(need)}, more than the "
            f"{_size(limit)} available; lower --n or --T (or simulate in several files with "
            f"different --seed)"
        )


def _size(nbytes: float) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if nbytes < 1024 or unit == "PiB":
            return f"{nbytes:.0f} {unit}" if unit == "bytes" else f"{nbytes:.1f} {unit}"
        nbytes /= 1024
    return f"{nbytes:.1f} PiB"

"""Property-based tests (hypothesis) of issue 14: random valid models and data never crash
a fit or give NaN, the same seed gives the same result, and random corruptions of valid
data (.npz and tables: CSV, TSV, Parquet), model and result files always end in a
`FabdslError` (exit 2, one line, no traceback) with ``--out`` untouched.

The default run is bounded to about a minute: few examples, small K and data, one restart,
and a fixed sequence of examples (``derandomize``) so that a fresh clone runs the same
cases. A longer, random run on demand::

    FABDSL_FUZZ=long python -m pytest tests/test_fuzz.py      # 10x the examples, random
    FABDSL_FUZZ_EXAMPLES=500 python -m pytest tests/test_fuzz.py

``FABDSL_FUZZ_TALLY=path.json`` writes the counts of inputs tried and handled cleanly.
"""

from __future__ import annotations

import collections
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from fuzzing import fuzz_settings, tally_fixture  # noqa: E402
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import fabdsl as fd  # noqa: E402
from fabdsl.cli import main  # noqa: E402
from fabdsl.errors import FabdslError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"paper_synthetic": ROOT / "models" / "paper_synthetic.py",
          "gaussian_hmm": ROOT / "models" / "gaussian_hmm.py"}
TRUTHS = {"paper_synthetic": ROOT / "examples" / "paper_synthetic.truth.json",
          "gaussian_hmm": ROOT / "examples" / "gaussian_hmm.truth.json"}

TALLY: collections.Counter = collections.Counter()
tally = tally_fixture(TALLY)


@pytest.fixture(scope="module")
def compiled():
    return {name: fd.load_model(path) for name, path in MODELS.items()}


# ---- random valid models and data -------------------------------------------------------------

@st.composite
def datasets(draw):
    """A model and valid arrays for it: lengths, missing values, scales from 1e-6 to 1e6."""
    name = draw(st.sampled_from(sorted(MODELS)))
    n = draw(st.integers(1, 4))
    T = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**16))
    scale = 10.0 ** draw(st.integers(-6, 6))
    shift = draw(st.sampled_from([0.0, 1.0, -1e3, 1e6])) * scale
    rng = np.random.default_rng(seed)
    arrays = {"observations": shift + scale * rng.standard_normal((n, T))}
    if name == "paper_synthetic":
        arrays["actions"] = rng.standard_normal((n, T)) * draw(st.sampled_from([1.0, 1e-3, 1e3]))
    missing = draw(st.sampled_from([0.0, 0.3, 1.0]))
    arrays["observations"][rng.random((n, T)) < missing] = np.nan
    if draw(st.booleans()):
        arrays["lengths"] = rng.integers(1, T + 1, size=n)
    K = draw(st.integers(1, 3))
    criterion = draw(st.sampled_from(["wfic", "fic", "ml"]))
    return name, arrays, K, criterion, seed


def _fit(compiled, name, arrays, K, criterion, seed):
    return fd.fit(compiled[name], arrays, criterion=criterion, max_states=K, restarts=1,
                  max_iter=15, seed=seed)


@fuzz_settings(12)
@given(case=datasets())
def test_a_fit_on_valid_data_never_crashes_nor_gives_nan(compiled, case):
    name, arrays, K, criterion, seed = case
    TALLY["valid data: tried"] += 1
    try:
        result = _fit(compiled, name, arrays, K, criterion, seed)
    except FabdslError:  # a clear refusal (e.g. data too small) is a clean outcome
        TALLY["valid data: refused with a FabdslError"] += 1
        TALLY["valid data: handled cleanly"] += 1
        return
    assert math.isfinite(result.wfic) and math.isfinite(result.train_log_likelihood)
    text = json.dumps(result.to_dict())
    assert "NaN" not in text and "Infinity" not in text
    assert ": null" not in json.dumps(result.parameters())
    TALLY["valid data: handled cleanly"] += 1


@fuzz_settings(4)
@given(case=datasets())
def test_the_same_seed_gives_the_same_result(compiled, case):
    name, arrays, K, criterion, seed = case
    TALLY["same seed: tried"] += 1
    try:
        a = _fit(compiled, name, arrays, K, criterion, seed).to_dict(reproducible=True)
    except FabdslError:
        TALLY["same seed: handled cleanly"] += 1
        return
    b = _fit(compiled, name, arrays, K, criterion, seed).to_dict(reproducible=True)
    assert json.dumps(a) == json.dumps(b)
    TALLY["same seed: handled cleanly"] += 1


@fuzz_settings(6)
@given(case=datasets())
def test_fic_is_at_most_the_log_likelihood(compiled, case):
    name, arrays, K, _, seed = case
    try:
        result = _fit(compiled, name, arrays, K, "fic", seed)
    except FabdslError:
        return
    assert result.wfic <= result.train_log_likelihood + 1e-6 * abs(result.train_log_likelihood)


# ---- corruptions of valid files ------------------------------------------------------------------

def _run_cli(argv, out: Path | None, capsys) -> int:
    """Run the CLI in-process; a traceback (an escaping exception) fails the test."""
    before = out.read_bytes() if out is not None and out.exists() else None
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc in (0, 2), (rc, err)
    assert "Traceback" not in err, err
    if rc == 2:
        lines = [line for line in err.strip().splitlines()
                 if not line.startswith("fabdsl: warning:")]
        assert len(lines) == 1 and lines[0].startswith("fabdsl: error:"), err
        if out is not None:
            assert (out.read_bytes() if out.exists() else None) == before, "--out changed"
    return rc


def _corrupt(draw, raw: bytes) -> bytes:
    """Flip, delete, insert or truncate bytes of `raw`."""
    data = bytearray(raw)
    for _ in range(draw(st.integers(1, 4))):
        how = draw(st.sampled_from(["flip", "delete", "insert", "truncate", "zero"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if how == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif how == "delete":
            del data[i:i + draw(st.integers(1, 64))]
        elif how == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif how == "truncate":
            del data[i:]
        else:
            data[i:i + 16] = bytes(min(16, len(data) - i))
    return bytes(data)


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory, compiled):
    folder = tmp_path_factory.mktemp("valid")
    arrays = fd.simulate(compiled["paper_synthetic"], TRUTHS["paper_synthetic"], n=4, T=6,
                         seed=1)
    data = folder / "data.npz"
    np.savez(data, observations=arrays["observations"], actions=arrays["actions"])
    result = folder / "result.json"
    assert main(["fit", str(MODELS["paper_synthetic"]), str(data), "--out", str(result),
                 "--quiet", "--max-states", "2", "--restarts", "1", "--max-iter", "5"]) == 0
    return {"data": data.read_bytes(), "result": json.loads(result.read_text()),
            "model": MODELS["paper_synthetic"].read_text()}


FIT = ["--quiet", "--max-states", "2", "--restarts", "1", "--max-iter", "5"]


@fuzz_settings(15)
@given(st.data())
def test_a_corrupted_data_file_fails_cleanly(valid_files, tmp_path_factory, capsys, data):
    folder = tmp_path_factory.mktemp("npz")
    bad = folder / "bad.npz"
    bad.write_bytes(_corrupt(data.draw, valid_files["data"]))
    out = folder / "result.json"
    out.write_text("previous")
    TALLY["corrupted .npz: tried"] += 1
    _run_cli(["fit", MODELS["paper_synthetic"], bad, "--out", out, *FIT], out, capsys)
    TALLY["corrupted .npz: handled cleanly"] += 1


CELL_EDITS = ["", "nan", "inf", "-inf", "1e400", "x", "NA", "1,5", '"', "0x10", "True", " 1",
              "1e-320", "-0", "9" * 30]


@pytest.fixture(scope="module")
def valid_table(valid_files, tmp_path_factory):
    """The valid data file's steps as CSV text, one row per step (issue 13's long format)."""
    pd = pytest.importorskip("pandas")
    folder = tmp_path_factory.mktemp("table")
    (folder / "d.npz").write_bytes(valid_files["data"])
    with np.load(folder / "d.npz") as npz:
        o, a = npz["observations"], npz["actions"]
    n, T = o.shape
    df = pd.DataFrame({"trial": np.repeat(np.arange(n), T), "time": np.tile(np.arange(T), n),
                       "o": o.ravel(), "a": a.ravel()})
    return df.to_csv(index=False)


@fuzz_settings(15)
@given(st.data())
def test_a_corrupted_table_file_fails_cleanly(valid_table, tmp_path_factory, capsys, data):
    """Cells replaced by junk, rows deleted or duplicated, a column dropped, bytes
    corrupted; as CSV, TSV or Parquet: a fit, or one clean line, --out untouched."""
    pd = pytest.importorskip("pandas")
    lines = valid_table.splitlines()
    how = data.draw(st.sampled_from(["cell", "row", "duplicate", "column", "bytes"]))
    if how == "cell":
        i = data.draw(st.integers(0, len(lines) - 1))
        cells = lines[i].split(",")
        cells[data.draw(st.integers(0, len(cells) - 1))] = data.draw(st.sampled_from(CELL_EDITS))
        lines[i] = ",".join(cells)
    elif how in ("row", "duplicate"):
        i = data.draw(st.integers(0, len(lines) - 1))
        if how == "row":
            del lines[i]
        else:
            lines.insert(i, lines[i])
    elif how == "column":
        j = data.draw(st.integers(0, 3))
        lines = [",".join(c for k, c in enumerate(line.split(",")) if k != j) for line in lines]
    text = ("\n".join(lines) + "\n").encode()
    if how == "bytes":
        text = _corrupt(data.draw, text)
    kind = data.draw(st.sampled_from(["csv", "tsv", "parquet"]))
    folder = tmp_path_factory.mktemp("table")
    bad = folder / f"bad.{kind}"
    if kind == "csv":
        bad.write_bytes(text)
    else:
        try:  # the damaged CSV's table, if pandas reads it, written in the other format
            df = pd.read_csv(io.BytesIO(text))
        except Exception:
            return
        if kind == "tsv":
            df.to_csv(bad, index=False, sep="\t")
        else:
            try:
                df.to_parquet(bad)
            except Exception:  # a column of mixed types pyarrow cannot write
                return
    out = folder / "result.json"
    out.write_text("previous")
    TALLY["corrupted table: tried"] += 1
    _run_cli(["fit", MODELS["paper_synthetic"], bad, "--sequence", "trial", "--order", "time",
              "--out", out, *FIT], out, capsys)
    TALLY["corrupted table: handled cleanly"] += 1


MODEL_EDITS = ["", "0", "-1", "1e400", "nan", "None", "'x'", "[]", "fd", "s", "(", "import os",
               "raise SystemExit(3)", "fd.Real()", "fd.free()", "100000", "2**40"]


@fuzz_settings(15)
@given(st.data())
def test_a_corrupted_model_file_fails_cleanly(valid_files, tmp_path_factory, capsys, data):
    """Lines deleted or duplicated, tokens replaced, bytes corrupted: `check` reports."""
    lines = valid_files["model"].splitlines()
    how = data.draw(st.sampled_from(["delete", "duplicate", "token", "bytes"]))
    i = data.draw(st.integers(0, len(lines) - 1))
    if how == "delete":
        del lines[i]
    elif how == "duplicate":
        lines.insert(i, lines[i])
    elif how == "token":
        words = lines[i].split(" ")
        j = data.draw(st.integers(0, len(words) - 1))
        words[j] = data.draw(st.sampled_from(MODEL_EDITS))
        lines[i] = " ".join(words)
    text = "\n".join(lines).encode()
    if how == "bytes":
        text = _corrupt(data.draw, text)
    folder = tmp_path_factory.mktemp("model")
    model = folder / "model.py"
    model.write_bytes(text)
    TALLY["corrupted model: tried"] += 1
    _run_cli(["check", model], None, capsys)
    TALLY["corrupted model: handled cleanly"] += 1


JSON_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                        st.sampled_from([0.0, -1.0, 1e308, -1e-320, 1e300]),
                        st.text(max_size=3), st.just([]), st.just({}), st.just([None]))


def _json_paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _json_paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _json_paths(v, (*prefix, i))


def _damage_json(draw, obj):
    obj = json.loads(json.dumps(obj))
    paths = [p for p in _json_paths(obj) if p]
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        parent = obj
        try:
            for step in path[:-1]:
                parent = parent[step]
            if draw(st.booleans()) and isinstance(parent, dict):
                del parent[path[-1]]
            else:
                parent[path[-1]] = draw(JSON_VALUES)
        except (KeyError, IndexError, TypeError):
            continue  # an earlier edit removed this path
    return obj


@fuzz_settings(20)
@given(st.data())
def test_a_corrupted_result_file_fails_cleanly(valid_files, tmp_path_factory, capsys, data):
    """A damaged result or truth file read by `simulate --params`, `decode --params`,
    `evaluate --data` (off-policy, the file as fit and behaviour) and `plot`."""
    folder = tmp_path_factory.mktemp("result")
    bad = folder / "bad.json"
    if data.draw(st.booleans()):
        text = json.dumps(_damage_json(data.draw, valid_files["result"]))
    else:
        text = _corrupt(data.draw, json.dumps(valid_files["result"]).encode()).decode(
            "utf-8", "replace")
    bad.write_text(text)
    out = folder / "sim.npz"
    out.write_bytes(b"previous")
    # drawn before the tally: a draw past the end of hypothesis's buffer abandons the
    # example, which would count as tried and not handled
    plot = data.draw(st.booleans())
    reader = data.draw(st.sampled_from(["simulate", "decode", "evaluate"]))
    TALLY["corrupted result: tried"] += 1
    model = MODELS["paper_synthetic"]
    if reader == "simulate":
        _run_cli(["simulate", model, "--params", bad, "--n", "2", "--T", "3", "-o", out], out,
                 capsys)
    else:
        logs = folder / "logs.npz"
        logs.write_bytes(valid_files["data"])
        if reader == "decode":
            _run_cli(["decode", model, logs, "--params", bad, "-o", out], out, capsys)
        else:
            report = folder / "report.json"
            report.write_text("previous")
            _run_cli(["evaluate", bad, "--model", model, "--data", logs, "--boot", "20",
                      "--json", report], report, capsys)
    if plot:
        pytest.importorskip("matplotlib")
        _run_cli(["plot", bad, "--out", folder], None, capsys)
    TALLY["corrupted result: handled cleanly"] += 1

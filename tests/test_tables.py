"""Logs as tables (issue 13): CSV, Parquet and pandas DataFrames in long format.

A table and the .npz file holding the same steps give the same data set and the same
fit; strings in a discrete column become integers, recorded in the result file; every
rule of the .npz contract applies, and a bad table names its column, sequence and row.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.cli import main
from fabdsl.errors import DataError, FabdslWarning

pd = pytest.importorskip("pandas")

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
TRUTH = str(ROOT / "examples" / "paper_synthetic.truth.json")
FAST = ["--max-states", "3", "--restarts", "1", "--max-iter", "30", "--quiet"]

# a model with a discrete action, for the categorical strings
DISCRETE = """
import fabdsl as fd
model = fd.Model("flags", states=fd.States(max=3))
a = model.action(fd.Discrete(2), name="answer")
o = model.observation(fd.Real(), name="rt")
model.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
model.act(a, fd.Categorical())
"""


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A small simulated data set (ragged lengths) as arrays and as a long table."""
    folder = tmp_path_factory.mktemp("tables")
    path = folder / "data.npz"
    assert main(["simulate", SYNTHETIC, "--params", TRUTH, "--n", "5", "--T", "9",
                 "--seed", "3", "-o", str(path)]) == 0
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in ("observations", "actions")}
    arrays["lengths"] = np.array([9, 4, 7, 9, 1])
    np.savez(path, **arrays)
    return path, arrays, long_table(arrays)


def long_table(arrays, ids=("u", "v", "w", "x", "y")):
    """One row per step, shuffled, with a sequence id and a (non-contiguous) order."""
    rows = []
    for i, n_steps in enumerate(arrays["lengths"]):
        for t in range(n_steps):
            rows.append({"trial": ids[i], "time": 10 * t + 3, "o": arrays["observations"][i, t],
                         "a": arrays["actions"][i, t]})
    df = pd.DataFrame(rows)
    return df.sample(frac=1.0, random_state=0).reset_index(drop=True)


def same_data(a, b):
    np.testing.assert_array_equal(a.lengths, b.lengths)
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(a.observations[a.mask], b.observations[b.mask])
    np.testing.assert_array_equal(a.actions[a.mask], b.actions[b.mask])


def test_a_dataframe_csv_and_parquet_give_the_npz_data(synthetic, tmp_path):
    path, _, df = synthetic
    model = fd.load_model(SYNTHETIC)
    reference = fd.load_data(path, model)
    df.to_csv(tmp_path / "d.csv", index=False)
    df.to_csv(tmp_path / "d.tsv", index=False, sep="\t")
    df.to_parquet(tmp_path / "d.parquet")
    for source in (df, tmp_path / "d.csv", tmp_path / "d.tsv", tmp_path / "d.parquet"):
        same_data(reference, fd.load_data(source, model, sequence="trial", order="time"))


def test_without_an_order_column_the_rows_order_counts(synthetic):
    _, arrays, df = synthetic
    model = fd.load_model(SYNTHETIC)
    ordered = df.sort_values(["trial", "time"]).drop(columns="time")
    same_data(fd.load_data(dict(arrays), model),
              fd.load_data(ordered, model, sequence="trial"))


def test_without_a_sequence_column_the_table_is_one_sequence():
    model = fd.load_model(SYNTHETIC)
    df = pd.DataFrame({"o": [1.0, 2.0, 3.0], "a": [0.5, 0.1, 0.2], "t": [3, 1, 2]})
    data = fd.load_data(df, model, order="t")
    assert data.n_sequences == 1 and data.max_length == 3
    np.testing.assert_array_equal(data.observations[0, :, 0], [2.0, 3.0, 1.0])


def test_fitting_the_csv_on_the_command_line_equals_fitting_the_npz(synthetic, tmp_path):
    path, _, df = synthetic
    df.to_csv(tmp_path / "d.csv", index=False)
    out_npz, out_csv = tmp_path / "npz.json", tmp_path / "csv.json"
    assert main(["fit", SYNTHETIC, str(path), "-o", str(out_npz), "--reproducible", *FAST]) == 0
    assert main(["fit", SYNTHETIC, str(tmp_path / "d.csv"), "--sequence", "trial", "--order",
                 "time", "-o", str(out_csv), "--reproducible", *FAST]) == 0
    a, b = json.loads(out_npz.read_text()), json.loads(out_csv.read_text())
    assert a["wfic"] == pytest.approx(b["wfic"], rel=1e-12)
    assert a["states"] == b["states"]


def test_decoding_and_evaluating_the_csv_equal_the_npz(synthetic, tmp_path):
    """`fabdsl decode` and `fabdsl evaluate --data` read a table with the fit's column
    options, and give what the .npz gives."""
    path, _, df = synthetic
    df.to_csv(tmp_path / "d.csv", index=False)
    fitted = tmp_path / "fit.json"
    assert main(["fit", SYNTHETIC, str(path), "-o", str(fitted), *FAST]) == 0
    table = [str(tmp_path / "d.csv"), "--sequence", "trial", "--order", "time"]
    out = {}
    for name, data in (("npz", [str(path)]), ("csv", table)):
        decoded = tmp_path / f"{name}.decoded.npz"
        assert main(["decode", SYNTHETIC, *data, "--params", str(fitted), "-o",
                     str(decoded)]) == 0
        evaluation = tmp_path / f"{name}.evaluation.json"
        assert main(["evaluate", str(fitted), "--model", SYNTHETIC, "--data", *data,
                     "--boot", "20", "--model-boot", "0", "--json", str(evaluation)]) == 0
        with np.load(decoded) as npz:
            out[name] = ({k: npz[k] for k in npz.files},
                         json.loads(evaluation.read_text()))
    (dec_a, ev_a), (dec_b, ev_b) = out["npz"], out["csv"]
    assert dec_a.keys() == dec_b.keys()
    for key in dec_a:
        np.testing.assert_allclose(dec_b[key], dec_a[key], rtol=1e-12, atol=1e-12)
    assert ev_b["value"] == pytest.approx(ev_a["value"], rel=1e-12)


def flags_table():
    return pd.DataFrame({"id": [1, 1, 1, 2, 2, 2], "t": [0, 1, 2, 0, 1, 2],
                         "rt": [0.3, 0.5, 0.4, 1.2, 0.9, 1.1],
                         "answer": ["inc", "cor", "cor", "cor", "inc", "cor"]})


def test_strings_of_a_discrete_column_become_sorted_categories(tmp_path):
    model_path = tmp_path / "flags.py"
    model_path.write_text(DISCRETE)
    model = fd.load_model(model_path)
    data = fd.load_data(flags_table(), model, sequence="id", order="t")
    np.testing.assert_array_equal(data.actions[..., 0], [[1, 0, 0], [0, 1, 0]])
    assert data.categories == {"answer": ["cor", "inc"]}


def test_a_pandas_categorical_and_declared_labels_fix_the_order(tmp_path):
    model_path = tmp_path / "flags.py"
    model_path.write_text(DISCRETE)
    df = flags_table()
    df["answer"] = pd.Categorical(df["answer"], categories=["inc", "cor"])
    data = fd.load_data(df, fd.load_model(model_path), sequence="id", order="t")
    np.testing.assert_array_equal(data.actions[..., 0], [[0, 1, 1], [1, 0, 1]])
    assert data.categories == {"answer": ["inc", "cor"]}
    model_path.write_text(DISCRETE.replace("fd.Discrete(2)",
                                           "fd.Discrete(2, labels=('inc', 'cor'))"))
    data = fd.load_data(flags_table(), fd.load_model(model_path), sequence="id", order="t")
    np.testing.assert_array_equal(data.actions[..., 0], [[0, 1, 1], [1, 0, 1]])


def test_the_result_file_records_the_mapping(tmp_path):
    model_path = tmp_path / "flags.py"
    model_path.write_text(DISCRETE)
    flags_table().to_csv(tmp_path / "flags.csv", index=False)
    out = tmp_path / "r.json"
    assert main(["fit", str(model_path), str(tmp_path / "flags.csv"), "--sequence", "id",
                 "--order", "t", "--criterion", "ml", "--max-states", "2", "--restarts", "1",
                 "--quiet", "-o", str(out)]) == 0
    assert json.loads(out.read_text())["data"]["categories"] == {"answer": ["cor", "inc"]}


def test_an_unused_column_is_ignored_with_a_warning():
    model = fd.load_model(SYNTHETIC)
    df = pd.DataFrame({"o": [1.0, 2.0], "a": [0.5, 0.1], "notes": ["x", "y"]})
    with pytest.warns(FabdslWarning, match="ignoring column.*'notes'"):
        fd.load_data(df, model)


# ---- bad tables: a DataError naming the column, the sequence and the row ------------------

def refused(df, match, model=SYNTHETIC, **kw):
    with pytest.raises(DataError, match=match):
        fd.load_data(df, fd.load_model(model), **kw)


def test_a_missing_declared_column_is_named():
    refused(pd.DataFrame({"o": [1.0]}), r"column\(s\) 'a' missing: the model declares the "
                                        r"action real as 'a'")


def test_a_missing_sequence_or_order_column_is_named():
    df = pd.DataFrame({"o": [1.0], "a": [0.0]})
    refused(df, "the sequence column 'id' is missing", sequence="id")
    refused(df, "the order column 'when' is missing", order="when")


def test_two_rows_at_the_same_place_of_a_sequence_are_named():
    df = pd.DataFrame({"id": ["p", "p", "q"], "t": [1, 1, 1], "o": [1.0, 2, 3],
                       "a": [0.0, 0, 0]})
    refused(df, r"table row 0 and table row 1 \(sequence 'p'\) have the same 't' = 1",
            sequence="id", order="t")


def test_a_non_finite_action_names_the_sequence_id_step_and_row():
    df = pd.DataFrame({"id": ["p", "p", "q"], "t": [2, 1, 1], "o": [1.0, 2, 3],
                       "a": [np.nan, 0, 0]})
    refused(df, r"column 'a' has NaN or infinity at sequence 'p', step 1 \(table row 0\)",
            sequence="id", order="t")


def test_a_string_in_a_real_column_names_its_line_in_the_csv(tmp_path):
    (tmp_path / "d.csv").write_text("o,a\n1.0,0.1\n2.0,oops\n")
    refused(tmp_path / "d.csv", r"column 'a' must hold numbers \(it is declared real\); "
                                r"table row 1, line 3 holds 'oops'")


def test_an_infinite_observation_and_a_huge_value_are_refused_as_in_npz():
    refused(pd.DataFrame({"o": [1.0, np.inf], "a": [0.0, 0.0]}),
            r"column 'o' is infinite at sequence 0, step 1 \(table row 1\); use NaN")
    refused(pd.DataFrame({"o": [1.0, 1e200], "a": [0.0, 0.0]}),
            r"column 'o' at sequence 0, step 1 \(table row 1\) is 1e\+200 in magnitude")


def test_an_unknown_or_an_extra_label_is_refused(tmp_path):
    model_path = tmp_path / "flags.py"
    model_path.write_text(DISCRETE)
    df = flags_table()
    df.loc[4, "answer"] = "maybe"
    refused(df, r"3 distinct labels \['cor', 'inc', 'maybe'\], more than the 2 categories",
            model=model_path, sequence="id", order="t")
    model_path.write_text(DISCRETE.replace("fd.Discrete(2)",
                                           "fd.Discrete(2, labels=('inc', 'cor'))"))
    refused(df, r"column 'answer' holds 'maybe' at table row 4, which is not one of its "
                r"categories \['inc', 'cor'\]", model=model_path, sequence="id", order="t")


def test_an_integer_outside_a_discrete_space_is_refused_as_in_npz(tmp_path):
    model_path = tmp_path / "flags.py"
    model_path.write_text(DISCRETE)
    df = flags_table()
    df["answer"] = [0, 1, 2, 0, 1, 0]
    refused(df, r"column 'answer' at sequence 1, step 2 \(table row 2\) is 2; the declared "
                r"space is discrete with categories 0 to 1", model=model_path,
            sequence="id", order="t")


def test_sequence_options_on_an_npz_file_are_refused(synthetic):
    path, _, _ = synthetic
    refused(path, "the sequence column 'id' applies to a table", sequence="id")


def test_an_empty_or_damaged_table_file_is_refused(tmp_path):
    (tmp_path / "e.csv").write_text("")
    refused(tmp_path / "e.csv", "the file is empty")
    (tmp_path / "h.csv").write_text("o,a\n")
    refused(tmp_path / "h.csv", "the table has no rows")
    (tmp_path / "b.parquet").write_bytes(b"not parquet at all")
    refused(tmp_path / "b.parquet", "cannot be read as a Parquet table")
    refused(tmp_path / "none.csv", "no such file")


def test_without_pandas_a_table_names_the_extra(tmp_path, monkeypatch):
    (tmp_path / "d.csv").write_text("o,a\n1.0,0.1\n")
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas then fails
    refused(tmp_path / "d.csv", r"needs pandas, which is not installed; pip install "
                                r"'fabdsl\[tables\]'")


def test_the_cli_reports_a_bad_table_in_one_line(tmp_path, capsys):
    (tmp_path / "d.csv").write_text("trial,o,a\n1,1.0,0.1\n1,2.0,\n")
    assert main(["fit", SYNTHETIC, str(tmp_path / "d.csv"), "--sequence", "trial",
                 *FAST]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fabdsl: error:") and "Traceback" not in err
    assert "column 'a' has NaN or infinity at sequence 1, step 1 (table row 1, line 3)" in err


def test_a_parser_error_is_reported_on_one_line(tmp_path, capsys):
    """pandas' C parser ends its message with a line break (found by tests/test_fuzz.py)."""
    (tmp_path / "d.csv").write_text("trial,o,a\n1,1.0,0.1\n1,2.0,0.3,4,5\n")
    assert main(["fit", SYNTHETIC, str(tmp_path / "d.csv"), "--sequence", "trial",
                 *FAST]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fabdsl: error:"), err
    assert "cannot be read as a CSV table (ParserError:" in err and "saw 5)" in err


def test_sequence_ids_of_mixed_types_are_grouped():
    model = fd.load_model(SYNTHETIC)
    df = pd.DataFrame({"id": ["x", 3, "x", 3], "o": [1.0, 2.0, 3.0, 4.0], "a": [0.0] * 4},
                      dtype=object).astype({"o": float, "a": float})
    data = fd.load_data(df, model, sequence="id")
    rows = sorted(data.observations[..., 0].tolist())
    assert rows == [[1.0, 3.0], [2.0, 4.0]]


def test_a_propensity_column_is_read_and_checked_as_the_npz_key(synthetic, tmp_path):
    """Off-policy evaluation reads the logger's propensities from a `propensity` column,
    validated by the rules of the .npz key (a value of 0 names its sequence id and row)."""
    _, arrays, df = synthetic
    model = fd.load_model(SYNTHETIC)
    df = df.assign(propensity=0.5 + 0.1 * df["time"] / df["time"].max())
    data = fd.load_data(df, model, sequence="trial", order="time")
    table = df.sort_values(["trial", "time"])
    for i, sid in enumerate(("u", "v", "w", "x", "y")):
        got = data.propensities[i, : data.lengths[i]]
        np.testing.assert_array_equal(got, table[table["trial"] == sid]["propensity"])
    bad = df.assign(propensity=df["propensity"].where(df.index != 3, 0.0))
    with pytest.raises(DataError,
                       match=r"column 'propensity' is not positive.*sequence 'v'.*table row 3"):
        fd.load_data(bad, model, sequence="trial", order="time")

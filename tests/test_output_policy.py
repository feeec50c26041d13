"""The output policy (fabdsl.io.atomic): an output may not be an input, a symbolic link, a
folder or a device; only regular files are written, by a rename in the same folder."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from test_cli_errors import FAST, SYNTHETIC, TRUTH, fail_cleanly, synthetic  # noqa: F401

from fabdsl.cli import main
from fabdsl.errors import FabdslError
from fabdsl.io.atomic import check_target, write_atomic, write_json, write_npz


@pytest.fixture
def data(tmp_path, synthetic):  # noqa: F811
    path = tmp_path / "data.npz"
    path.write_bytes(Path(synthetic["path"]).read_bytes())
    return path


def _fit(data, out):
    return ["fit", SYNTHETIC, data, "--out", out, "--quiet", *FAST]


def test_out_equal_to_the_data_file_is_refused(capsys, tmp_path, data):
    before = data.read_bytes()
    err = fail_cleanly(capsys, tmp_path, _fit(data, data))
    assert "data file" in err and "overwrite an input" in err
    assert data.read_bytes() == before


def test_out_naming_the_data_by_another_path_or_a_hard_link_is_refused(capsys, tmp_path,
                                                                       data):
    other = tmp_path / "sub" / ".." / "data.npz"
    (tmp_path / "sub").mkdir()
    fail_cleanly(capsys, tmp_path, _fit(data, other))
    link = tmp_path / "hard.npz"
    os.link(data, link)
    err = fail_cleanly(capsys, tmp_path, _fit(data, link))
    assert "is the data file" in err


def test_out_equal_to_the_model_file_is_refused(capsys, tmp_path, data):
    model = tmp_path / "model.py"
    model.write_text(Path(SYNTHETIC).read_text())
    err = fail_cleanly(capsys, tmp_path, ["fit", model, data, "--out", model, "--quiet",
                                          *FAST])
    assert "model file" in err
    assert model.read_text() == Path(SYNTHETIC).read_text()


def test_simulate_onto_its_params_file_is_refused(capsys, tmp_path):
    params = tmp_path / "truth.json"
    params.write_text(Path(TRUTH).read_text())
    err = fail_cleanly(capsys, tmp_path, ["simulate", SYNTHETIC, "--params", params,
                                          "--n", "2", "--T", "3", "-o", params])
    assert "parameters file" in err
    assert json.loads(params.read_text()) == json.loads(Path(TRUTH).read_text())


def test_a_symbolic_link_is_refused_and_kept(capsys, tmp_path, data):
    target = tmp_path / "elsewhere.json"
    target.write_text("kept")
    link = tmp_path / "result.json"
    link.symlink_to(target)
    err = fail_cleanly(capsys, tmp_path, _fit(data, link))
    assert "symbolic link" in err
    assert link.is_symlink() and target.read_text() == "kept"


@pytest.mark.skipif(not Path("/dev/full").is_char_device(), reason="no /dev/full")
def test_a_device_is_refused_and_left_a_device(capsys, tmp_path):
    err = fail_cleanly(capsys, tmp_path, ["simulate", SYNTHETIC, "--params", TRUTH,
                                          "--n", "2", "--T", "3", "-o", "/dev/full"])
    assert "not a regular file" in err
    assert Path("/dev/full").is_char_device()


def test_a_fifo_and_a_folder_are_refused(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(FabdslError, match="not a regular file"):
        check_target(fifo)
    with pytest.raises(FabdslError, match="is a folder"):
        check_target(tmp_path)


def test_write_atomic_replaces_a_regular_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    write_atomic(target, lambda fh: fh.write(b"new"))
    assert target.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_write_json_and_write_npz_round_trip_and_keep_the_policy(tmp_path):
    """The JSON and .npz writers read back what they were given, leave no temporary, and
    refuse an output that is an input, naming what it is."""
    import numpy as np

    obj = {"a": [1, 2.5], "b": {"c": None}}
    write_json(tmp_path / "o.json", obj, what="result file")
    assert json.loads((tmp_path / "o.json").read_text()) == obj
    arrays = {"x": np.arange(6.0).reshape(2, 3), "seed": np.array(7)}
    write_npz(tmp_path / "o.npz", arrays, what="data file")
    with np.load(tmp_path / "o.npz") as got:
        assert sorted(got.files) == ["seed", "x"]
        np.testing.assert_array_equal(got["x"], arrays["x"])
        assert got["seed"] == 7
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.json", "o.npz"]
    with pytest.raises(FabdslError, match="decoded file .* is the model file"):
        write_npz(tmp_path / "o.json", arrays, what="decoded file",
                  inputs=[("model file", tmp_path / "o.json")])
    with pytest.raises(FabdslError, match="evaluation file .* is a folder"):
        write_json(tmp_path, obj, what="evaluation file")


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")

    def fail(fh):
        fh.write(b"partial")
        raise OSError(28, "No space left on device")

    with pytest.raises(FabdslError, match="No space left"):
        write_atomic(target, fail)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_reproducible_results_compare_equal_byte_for_byte(tmp_path, data):
    """--reproducible leaves out seconds and options.jobs: two runs, one with --jobs 2,
    give identical files; without it the files carry both fields."""
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    for out, jobs in ((a, "1"), (b, "2")):
        assert main([*map(str, _fit(data, out)), "--reproducible", "--jobs", jobs,
                     "--restarts", "2"]) == 0
    assert a.read_bytes() == b.read_bytes()
    assert main([*map(str, _fit(data, c)), "--restarts", "2"]) == 0
    full, short = json.loads(c.read_text()), json.loads(a.read_text())
    assert "seconds" in full and "jobs" in full["options"]
    assert "seconds" not in short and "jobs" not in short["options"]
    assert {k: v for k, v in full.items() if k not in ("seconds", "options", "restarts")} == \
        {k: v for k, v in short.items() if k not in ("options", "restarts")}

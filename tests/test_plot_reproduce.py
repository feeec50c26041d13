"""fabdsl.plot, `fabdsl plot`, and examples/reproduce_paper.py at a toy size."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

import fabdsl as fd
from fabdsl.cli import main

pytest.importorskip("matplotlib")
from fabdsl import plot  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "models" / "paper_synthetic.py"
MIXTURE = ROOT / "models" / "paper_synthetic_mixture.py"
TRUTH = ROOT / "examples" / "paper_synthetic.truth.json"
PNG = b"\x89PNG\r\n\x1a\n"


def _is_png(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG


@pytest.fixture(scope="module")
def sim():
    return fd.simulate(MODEL, TRUTH, n=30, T=30, seed=3)


@pytest.fixture(scope="module")
def normal_fit(sim):
    return fd.fit(MODEL, sim, restarts=1, max_states=4)


@pytest.fixture(scope="module")
def mixture_fit(sim):
    model = fd.baselines.with_max_components(fd.load_model(MIXTURE), 2)
    return fd.fit(model, sim, restarts=1, max_states=4)


@pytest.mark.parametrize("which", ["normal_fit", "mixture_fit"])
def test_plot_functions_write_pngs(which, request, sim, tmp_path):
    result = request.getfixturevalue(which)
    fig, ax = plot.new_figure()
    assert plot.plot_trace(result, ax=ax) is ax
    plot.save_figure(fig, tmp_path / "trace.png")
    fig, ax = plot.new_figure()
    plot.plot_policies(result.to_dict(), TRUTH, ax=ax)  # a dict, as read from a file
    labels = [line.get_label() for line in ax.get_lines()]
    assert sum("true" in s for s in labels) == 3 and sum("fitted" in s for s in labels) \
        == result.n_states
    plot.save_figure(fig, tmp_path / "policies.png")
    fig = plot.plot_sequence(result, sim, i=1)
    plot.save_figure(fig, tmp_path / "sequence.png")
    for name in ("trace.png", "policies.png", "sequence.png"):
        assert _is_png(tmp_path / name)
    # only the PNGs: the temporary files were renamed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policies.png", "sequence.png",
                                                          "trace.png"]


def test_trace_marks_accepted_moves(normal_fit):
    moves = [e for e in normal_fit.events if e.get("event") == "move"]
    ax = plot.plot_trace(normal_fit)
    assert len(ax.texts) == len(moves)
    assert len(ax.right_ax.get_lines()) == 1  # K


def test_mixture_policy_density_integrates_to_one(mixture_fit):
    import numpy as np

    x = np.linspace(-15, 15, 20001)
    for state in mixture_fit.parameters()["states"]:
        pdf = plot._policy_pdf(x, state["policy"], "normal")
        assert abs(pdf.sum() * (x[1] - x[0]) - 1) < 1e-3


def test_cli_plot(normal_fit, sim, tmp_path, capsys):
    result_path = tmp_path / "r.json"
    normal_fit.save(result_path)
    data = tmp_path / "d.npz"
    import numpy as np

    np.savez(data, **sim)
    out = tmp_path / "figs"
    out.mkdir()
    assert main(["plot", str(result_path), "--truth", str(TRUTH), "--out", str(out),
                 "--data", str(data), "--model", str(MODEL)]) == 0
    assert all(_is_png(out / n) for n in ("trace.png", "policies.png", "sequence.png"))
    assert "wrote" in capsys.readouterr().out


def test_cli_plot_errors(normal_fit, tmp_path, capsys):
    assert main(["plot", str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert "missing.json: no such file" in err and "Traceback" not in err
    normal_fit.save(tmp_path / "r.json")
    (tmp_path / "file").write_text("")
    assert main(["plot", str(tmp_path / "r.json"), "--out", str(tmp_path / "file")]) == 2
    assert "file: not a folder" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "r.json"), "--out", str(tmp_path / "new" / "figs")]) == 0
    assert _is_png(tmp_path / "new" / "figs" / "trace.png")
    capsys.readouterr()
    assert main(["plot", str(tmp_path / "r.json"), "--out", str(tmp_path),
                 "--data", "x.npz"]) == 2
    assert "--data needs --model" in capsys.readouterr().err


def test_missing_matplotlib_is_a_clear_error(monkeypatch, normal_fit):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib fails
    with pytest.raises(fd.FabdslError, match=r"pip install 'fabdsl\[plot\]'"):
        plot.plot_trace(normal_fit)


def test_reproduction_toy_end_to_end(tmp_path):
    spec = importlib.util.spec_from_file_location("reproduce_paper",
                                                  ROOT / "examples" / "reproduce_paper.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--out", str(tmp_path), "--sizes", "300", "--trials", "1", "--agents",
                     "20", "--steps", "20", "--single-nt", "300", "--max-states", "4",
                     "--j-max", "2", "--heli-n", "3", "--bic-model", "single"]) == 0
    text = (tmp_path / "results.md").read_text(encoding="utf-8")
    for header in ("## Table 1: selected K", "## Table 2: mean discounted reward",
                   "## Table 3: selected J", "## The published tables",
                   "## Seconds per fit", "## Discussion"):
        assert header in text
    assert "| 300 |" in text and "not reimplemented" in text and "12000" in text
    for name in ("fig1_trace.png", "fig2_policies.png", "fig3_helicopter_sequence.png"):
        assert _is_png(tmp_path / "figures" / name)
    saved = json.loads((tmp_path / "results.json").read_text(encoding="utf-8"))
    assert {r["method"] for r in saved["fits"]} == {"wfic", "fic", "bic"}
    assert all(r["K"] >= 1 and r["seconds"] > 0 for r in saved["fits"])
    # the report can be rebuilt from the saved numbers alone
    (tmp_path / "results.md").unlink()
    assert mod.main(["--out", str(tmp_path), "--from-json", str(tmp_path / "results.json")]) \
        == 0
    assert (tmp_path / "results.md").read_text(encoding="utf-8") == text

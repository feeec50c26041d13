"""Figures for every model kind: densities from the compiled log-density (Normal, Laplace,
Categorical bars, mixtures, user families), the transition heatmap, the smoothed posterior
with its colour bar, the trace's move labels inside the axes; `fabdsl plot` for an HMM and
a Categorical policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd

pytest.importorskip("matplotlib")
from fabdsl import plot  # noqa: E402
from fabdsl.cli import main  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
GAUSSIAN = str(ROOT / "models" / "gaussian_hmm.py")
GAUSSIAN_TRUTH = str(ROOT / "examples" / "gaussian_hmm.truth.json")
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
TRUTH = str(ROOT / "examples" / "paper_synthetic.truth.json")
POISSON = str(ROOT / "models" / "poisson_hmm.py")
DISCRETE = str(ROOT / "tests" / "models" / "discrete_actions.py")
PNG = b"\x89PNG\r\n\x1a\n"

CATEGORICAL = {"states": [{"value": v, "observation": {"loc": v}, "policy": {"probs": p}}
                          for v, p in ((1, [0.7, 0.2, 0.1]), (2, [0.1, 0.3, 0.6]))],
               "transition": {"probs": [[0.9, 0.1], [0.2, 0.8]]}}


def _is_png(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG


@pytest.fixture(scope="module")
def hmm_fit():
    sim = fd.simulate(GAUSSIAN, GAUSSIAN_TRUTH, n=20, T=40, seed=1)
    return fd.fit(GAUSSIAN, sim, criterion="fic", restarts=1), sim


def test_real_densities_integrate_to_one():
    """The curves are densities: Normal, Laplace and a user family (Poisson on a grid of
    counts sums to one)."""
    ax = plot.plot_densities(GAUSSIAN_TRUTH, "observation", model=GAUSSIAN)
    for line in ax.get_lines():
        x, y = line.get_data()
        assert abs(np.trapezoid(y, x) - 1) < 0.02, line.get_label()
    laplace = fd.Model("laplace-policy", states=fd.States(max=2))
    a, o = laplace.action(fd.Real()), laplace.observation(fd.Real())
    laplace.observe(o, fd.Normal(loc=laplace.state, scale=1))
    laplace.act(a, fd.Laplace(loc=fd.free(), scale=fd.free(fd.positive)))
    laplace.transition(fd.Tabular())
    params = {"states": [{"value": v, "observation": {}, "policy": {"loc": m, "scale": s}}
                         for v, m, s in ((1, -1.0, 0.5), (2, 1.5, 1.0))],
              "transition": {"probs": [[0.9, 0.1], [0.1, 0.9]]}}
    ax = plot.plot_densities(params, "policy", model=laplace)
    for line in ax.get_lines():
        x, y = line.get_data()
        assert abs(np.trapezoid(y, x) - 1) < 0.02
    poisson = {"states": [{"value": 1, "observation": {"rate": 2.0}}],
               "transition": {"probs": [[1.0]]}, "initial": {"probs": [1.0]}}
    fam = fd.load_model(POISSON).observation
    counts = np.arange(60, dtype=float)[:, None]
    decoder = fd.Decoder(POISSON, poisson)
    pmf = np.exp(fam.log_density(counts, decoder.state_values,
                                 decoder.params["emissions"][0]))[:, 0]
    assert abs(pmf.sum() - 1) < 1e-9
    ax = plot.plot_densities(poisson, "observation", model=POISSON)
    assert ax.get_lines()[0].get_data()[0].min() >= 0  # a count family: not below 0


def test_categorical_policy_is_bars_of_its_probabilities():
    ax = plot.plot_densities(CATEGORICAL, "policy", model=DISCRETE, truth=CATEGORICAL)
    heights = np.array([p.get_height() for p in ax.patches]).reshape(4, 3)  # 2 fitted, 2 true
    np.testing.assert_allclose(heights[:2], [[0.7, 0.2, 0.1], [0.1, 0.3, 0.6]], atol=1e-12)
    np.testing.assert_allclose(heights[2:], heights[:2])


def test_mixture_policy_density(tmp_path):
    import fabdsl.baselines as baselines

    model = baselines.with_max_components(
        fd.load_model(ROOT / "models" / "paper_synthetic_mixture.py"), 2)
    sim = fd.simulate(SYNTHETIC, TRUTH, n=20, T=30, seed=3)
    result = fd.fit(model, sim, restarts=1, max_states=3, max_iter=40)
    ax = plot.plot_densities(result, "policy")
    for line in ax.get_lines():
        x, y = line.get_data()
        assert abs(np.trapezoid(y, x) - 1) < 0.03


def test_transitions_heatmap_has_its_numbers_and_a_colour_bar(hmm_fit):
    result, _ = hmm_fit
    fig = plot.plot_transitions(result)
    heat, bar = fig.axes
    K = result.n_states
    assert len(heat.texts) == K * K
    np.testing.assert_allclose(heat.images[0].get_array(),
                               np.array(result.parameters()["transition"]["probs"]))
    assert bar.get_ylabel() == "probability"
    by_action = {"states": [{"value": 1}, {"value": 2}], "transition": {
        "family": "tabular", "probs": [[[0.9, 0.1], [0.2, 0.8]], [[0.5, 0.5], [0.3, 0.7]]]}}
    assert len(plot.plot_transitions(by_action).axes) == 4  # two panels, two colour bars


def test_posterior_has_a_colour_bar_and_the_viterbi_path(hmm_fit):
    result, sim = hmm_fit
    fig = plot.plot_posterior(result, sim, i=2)
    top, bottom, bar = fig.axes
    assert "sequence" in bar.get_ylabel()
    path = result.viterbi(sim)[0][2]
    order = np.argsort(result.state_values)
    drawn = [ln for ln in bottom.get_lines() if ln.get_label() == "Viterbi path"][0]
    np.testing.assert_array_equal(order[drawn.get_ydata().astype(int)], path)


def test_true_states_are_drawn_on_the_fitted_state_that_holds_their_mass(hmm_fit):
    """A fit's labels are not the simulator's (the Gaussian HMM keeps values 2, 4, 6 of
    its candidates for the truth's 1, 2, 3): on well-separated states each true state
    lands on the fitted state the posterior gives it, so the dots follow the MAP path."""
    truth = np.array([0, 0, 1, 1, 2, 2, 1])
    post = np.eye(3)[[2, 2, 0, 0, 1, 1, 0]] * 0.9 + 0.1 / 3
    np.testing.assert_array_equal(plot._matched_states(truth, post), [2, 2, 0, 0, 1, 1, 0])
    result, sim = hmm_fit
    fig = plot.plot_posterior(result, sim, i=2)
    bottom = fig.axes[1]
    lines = {ln.get_label(): ln.get_ydata() for ln in bottom.get_lines()}
    dots = lines["true state (matched by posterior mass)"]
    assert np.mean(dots == lines["Viterbi path"]) > 0.9


def test_trace_move_labels_stay_inside_the_axes_below_the_title():
    sim = fd.simulate(SYNTHETIC, TRUTH, n=30, T=30, seed=3)
    result = fd.fit(SYNTHETIC, sim, restarts=1, max_states=5)
    assert any(e.get("event") == "move" for e in result.events)
    fig, ax = plot.new_figure()
    plot.plot_trace(result, ax=ax)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = ax.get_window_extent(renderer)
    title = ax.title.get_window_extent(renderer)
    for text in ax.texts:
        extent = text.get_window_extent(renderer)
        assert extent.y1 <= box.y1 + 1 and extent.y0 >= box.y0 - 1
        assert not extent.overlaps(title)
    # the axes keep most of the figure's height (labels above it squashed it to half)
    assert box.height > 0.6 * fig.bbox.height


def test_cli_plot_for_an_hmm_and_a_categorical_policy(tmp_path, hmm_fit, capsys):
    result, sim = hmm_fit
    result.save(tmp_path / "hmm.json")
    np.savez(tmp_path / "hmm.npz", **sim)
    out = tmp_path / "hmm"
    out.mkdir()
    assert main(["plot", str(tmp_path / "hmm.json"), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["trace.png", "transitions.png"]
    assert main(["plot", str(tmp_path / "hmm.json"), "--out", str(out), "--model", GAUSSIAN,
                 "--truth", GAUSSIAN_TRUTH, "--data", str(tmp_path / "hmm.npz")]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["observations.png", "posterior.png",
                                                     "trace.png", "transitions.png"]
    assert all(_is_png(p) for p in out.iterdir())
    sim2 = fd.simulate(DISCRETE, CATEGORICAL, n=20, T=20, seed=0)
    cat = fd.fit(DISCRETE, sim2, criterion="fic", restarts=1)
    cat.save(tmp_path / "cat.json")
    out2 = tmp_path / "cat"
    out2.mkdir()
    assert main(["plot", str(tmp_path / "cat.json"), "--out", str(out2), "--model",
                 DISCRETE]) == 0
    assert sorted(p.name for p in out2.iterdir()) == ["observations.png", "policies.png",
                                                      "trace.png", "transitions.png"]
    capsys.readouterr()


def test_cli_plot_names_the_result_file_and_the_sequence_at_fault(tmp_path, hmm_fit, capsys):
    """Another model names the result file (the message said "parameters ... the decoder's
    model"); a sequence past the data names --sequence and the data file (it named the
    API's plot_posterior); another version of the model is one warning naming the result
    file (there was one per figure, naming "parameters"). Nothing is written."""
    result, sim = hmm_fit
    res, data, out = tmp_path / "hmm.json", tmp_path / "hmm.npz", tmp_path / "figures"
    result.save(res)
    np.savez(data, **sim)

    def refused(*argv):
        assert main(["plot", str(res), "--out", str(out), *map(str, argv)]) == 2
        assert not any(out.iterdir())
        return capsys.readouterr().err

    err = refused("--model", SYNTHETIC)
    assert f"result file {res} was fitted with model 'gaussian-hmm'" in err
    assert "the plot's model is 'paper-synthetic'" in err
    n = len(sim["observations"])
    err = refused("--model", GAUSSIAN, "--data", data, "--sequence", n)
    assert f"--sequence {n}: data file {data} holds sequences 0 to {n - 1}" in err
    edited = tmp_path / "gaussian_hmm.py"
    edited.write_text(Path(GAUSSIAN).read_text() + "\n# edited\n")
    assert main(["plot", str(res), "--out", str(out), "--model", str(edited),
                 "--data", str(data)]) == 0
    err = capsys.readouterr().err
    assert err.count("fabdsl: warning:") == 1, err
    assert f"result file {res} was fitted with another version" in err


def test_a_linear_gaussian_policy_is_left_out_with_the_reason():
    model = fd.load_model(ROOT / "tests" / "models" / "linear_policy.py")
    assert "features" in plot.undrawable(model.policy)
    assert plot.undrawable(model.observation) is None

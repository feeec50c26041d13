"""Figures of a fit, after the paper's: the criterion trace (Fig. 1), the policy density of
each state against the truth (Fig. 2) and one sequence with its filtered belief (Fig. 3);
and for any model: each state's observation or policy density evaluated from the compiled
log-density (`plot_densities`: Normal, Laplace, Categorical as bars, mixtures, user
families), the transition matrix (`plot_transitions`) and the smoothed posterior of a
sequence (`plot_posterior`).

matplotlib is an optional extra (``pip install 'fabdsl[plot]'``): it is imported inside the
functions, so ``import fabdsl`` never needs it. Figures made here are drawn on the Agg
canvas directly (`matplotlib.figure.Figure` with `FigureCanvasAgg`), not through pyplot,
so plotting neither needs a display nor changes the backend of a user's own session.
Given an ``ax``, the functions draw on it and leave its figure alone.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .errors import FabdslError
from .io.atomic import write_atomic
from .result import FitResult, read_result

__all__ = ["new_figure", "plot_densities", "plot_policies", "plot_posterior", "plot_sequence",
           "plot_trace", "plot_transitions", "save_figure"]

_MISSING = "plotting needs matplotlib: pip install 'fabdsl[plot]'"


def _matplotlib():
    """The matplotlib module, or the FabdslError that says how to install it."""
    try:
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
        from matplotlib.figure import Figure  # noqa: F401
    except ImportError:
        raise FabdslError(_MISSING) from None
    return matplotlib


def new_figure(nrows: int = 1, ncols: int = 1, figsize=(6.4, 4.0), **kwargs):
    """A figure on the Agg canvas and its axes, as ``plt.subplots`` would return them."""
    _matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, **kwargs)
    return fig, axes


def save_figure(fig, path: str | Path, dpi: int = 120, inputs=()) -> None:
    """Write `fig` as a PNG atomically: rendered in memory, then a temporary file renamed;
    `inputs` (``(description, path)``) are files `path` may not be."""
    write_png(render_png(fig, dpi), path, inputs)


def render_png(fig, dpi: int = 120) -> bytes:
    """`fig` rendered as PNG bytes, in memory."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def write_png(png: bytes, path: str | Path, inputs=()) -> None:
    """PNG bytes written atomically (a temporary file renamed); `inputs` as in
    `save_figure`."""
    write_atomic(path, lambda fh: fh.write(png), what="figure", inputs=inputs)


def _as_dict(result) -> dict:
    """The result file's content from a FitResult, a dict or the path of a result file."""
    if isinstance(result, FitResult):
        return result.to_dict()
    if isinstance(result, dict):
        return result
    if isinstance(result, (str, Path)):
        return read_result(result)
    raise FabdslError(f"expected a FitResult, a result dict or a result file path, got "
                      f"{type(result).__name__}")


def _axes(ax, **fig_kwargs):
    if ax is not None:
        return ax
    return new_figure(**fig_kwargs)[1]


# ---- Fig. 1: the criterion and K over the iterations -----------------------------------------

def plot_trace(result, ax=None):
    """The criterion (left axis) and K (right axis) over the kept path's iterations.

    Accepted moves are marked where their run starts on the path: the first iteration whose
    ``stage`` is the move's label (``events`` do not carry an iteration number).

    Parameters
    ----------
    result
        A `FitResult`, a result dict (`FitResult.to_dict`, `fd.read_result`) or the path of
        a result file.
    ax
        A matplotlib Axes to draw on; default a new figure.

    Returns
    -------
    matplotlib.axes.Axes
        The criterion's axes; the K axes is its twin (``ax.right_ax``).
    """
    d = _as_dict(result)
    history = d.get("history") or []
    if not history:
        raise FabdslError("plot_trace: the result has no iteration history")
    ax = _axes(ax)
    x = np.arange(1, len(history) + 1)
    # float() and int(): a hand-edited string is an error, not a category axis
    crit = np.array([np.nan if h.get("wfic") is None else float(h["wfic"]) for h in history])
    K = np.array([int(h["n_states"]) for h in history])
    name = d.get("criterion", "wfic")
    name = {"wfic": "wFIC", "fic": "FIC", "ml": "log-likelihood"}.get(name, name)
    ax.plot(x, crit, color="C0", lw=1.5, label=name)
    ax.set_xlabel("iteration (kept path)")
    ax.set_ylabel(name, color="C0")
    right = ax.twinx()
    right.step(x, K, where="post", color="C1", lw=1.2, label="K")
    right.set_ylabel("K (number of states)", color="C1")
    right.set_ylim(0, max(K.max(), 1) + 1)
    right.yaxis.get_major_locator().set_params(integer=True)
    ax.right_ax = right
    stages = [h.get("stage") for h in history]
    for e in d.get("events") or []:
        if e.get("event") != "move" or e.get("move") not in stages:
            continue
        i = stages.index(e["move"])
        ax.axvline(x[i], color="0.5", ls=":", lw=1)
        ax.plot(x[i], crit[i], "v", color="C3", ms=7)
        # the label stands inside the axes, along the move's line from the bottom: it can
        # neither cover the title nor push the plot down (as labels above the curve did)
        ax.annotate(e["move"], xy=(x[i], 0.03), xycoords=("data", "axes fraction"),
                    xytext=(2, 0), textcoords="offset points", fontsize=7, rotation=90,
                    va="bottom", ha="left", color="0.3", annotation_clip=True)
    ax.set_title(f"{name} and K over the iterations (selected K = {d.get('n_states')})")
    return ax


# ---- Fig. 2: the policy density of each state ------------------------------------------------

def _component_pdf(x: np.ndarray, comp: dict, family: str) -> np.ndarray:
    loc, scale = float(comp["loc"]), float(comp["scale"])
    if family == "laplace":
        return np.exp(-np.abs(x - loc) / scale) / (2 * scale)
    return np.exp(-0.5 * ((x - loc) / scale) ** 2) / (scale * np.sqrt(2 * np.pi))


def _policy_pdf(x: np.ndarray, policy: dict, family: str) -> np.ndarray | None:
    """Density of a state's policy entry on `x`; None for a layout without loc and scale."""
    if "components" in policy:
        comps, weights = policy["components"], policy.get("weights")
        weights = weights if weights is not None else [1 / len(comps)] * len(comps)
        if not all("loc" in c and "scale" in c for c in comps):
            return None
        return sum(w * _component_pdf(x, c, family) for w, c in zip(weights, comps, strict=True))
    if "loc" in policy and "scale" in policy:
        return _component_pdf(x, policy, family)
    return None


def _policy_family(result) -> str:
    """'laplace' when a FitResult's policy (or its mixture's component) is Laplace; result
    dicts do not name the family, so they are read as Normal."""
    model = getattr(result, "model", None)
    fam = getattr(model, "policy", None)
    decl = getattr(getattr(fam, "component", None), "family", None) or getattr(fam, "family",
                                                                                None)
    return "laplace" if type(decl).__name__ == "Laplace" else "normal"


def _components(policy: dict) -> int:
    return len(policy["components"]) if "components" in policy else 1


def plot_policies(result, truth=None, ax=None, family: str | None = None):
    """The estimated policy density of each state, against the truth's if given (Fig. 2).

    Normal (and Laplace) policies are drawn from ``loc``/``scale``; mixtures from
    ``weights`` and ``components`` (the layout of docs/file-formats.md). States are matched
    to the truth's by their value and share its colour; the truth is dashed.

    Parameters
    ----------
    result
        A `FitResult`, a result dict or the path of a result file.
    truth
        Optional truth (or second result): a dict or the path of a truth file.
    ax
        A matplotlib Axes to draw on; default a new figure.
    family
        ``"normal"`` or ``"laplace"``: the density of ``loc``/``scale`` entries. Default:
        the FitResult's policy family, Normal for dicts and files.

    Returns
    -------
    matplotlib.axes.Axes
    """
    family = (family or _policy_family(result)).lower()
    if family not in ("normal", "laplace"):
        raise FabdslError(f"plot_policies: family {family!r}: expected 'normal' or 'laplace'")
    d = _as_dict(result)
    t = None if truth is None else (read_result(truth, what="truth file")
                                    if isinstance(truth, (str, Path)) else truth)
    rows = [(s, "fitted") for s in d["states"]]
    rows += [] if t is None else [(s, "true") for s in t["states"]]
    spans = []
    for s, _ in rows:
        p = s.get("policy") or {}
        for c in p.get("components", [p]):
            if "loc" in c and "scale" in c:
                spans.append((float(c["loc"]) - 4 * float(c["scale"]),
                              float(c["loc"]) + 4 * float(c["scale"])))
    if not spans:
        raise FabdslError("plot_policies: no state has a policy with loc and scale to draw")
    x = np.linspace(min(a for a, _ in spans), max(b for _, b in spans), 400)
    ax = _axes(ax)
    values = sorted({float(s["value"]) for s, _ in rows})
    colour = {v: f"C{i % 10}" for i, v in enumerate(values)}
    for s, kind in rows:
        pdf = _policy_pdf(x, s.get("policy") or {}, family)
        if pdf is None:
            continue
        v = float(s["value"])
        J = _components(s["policy"])
        label = f"state {v:g} {kind}" + (f" (J={J})" if "components" in s["policy"] else "")
        ax.plot(x, pdf, color=colour[v], lw=1.8 if kind == "fitted" else 1.2,
                ls="-" if kind == "fitted" else "--", label=label)
    ax.set_xlabel("action a")
    ax.set_ylabel("policy density π_k(a)")
    ax.set_title(f"policy of each state (K = {len(d['states'])}"
                 + ("" if t is None else f"; true K = {len(t['states'])}") + ")")
    ax.legend(fontsize=7)
    return ax


# ---- Fig. 3: one sequence and its filtered belief --------------------------------------------

def plot_sequence(result, data, i: int = 0, model=None, title: str | None = None):
    """One sequence's observations and actions, and the filtered belief over the states.

    The belief is the agent's filter b_t (`fd.AgentBatch.beliefs`): the observations up to
    t and the actions up to t - 1. True states, when the data carry them (simulated data),
    are drawn over it.

    Parameters
    ----------
    result
        A `FitResult`; or a result dict or path, then with `model`.
    data
        A data file path, a dict of arrays (e.g. `fd.simulate`'s) or a `Dataset`.
    i
        The sequence to draw.
    model
        The model the result was fitted with, when `result` is not a `FitResult`.
    title
        Figure title (default names the model and the sequence).

    Returns
    -------
    matplotlib.figure.Figure
        Two panels: observations and actions over t, and the belief (states × t).
    """
    _matplotlib()
    from .agent import AgentBatch
    from .api import load_data, load_model

    if isinstance(result, FitResult):
        batch = AgentBatch(result)
    else:
        if model is None:
            raise FabdslError("plot_sequence: a result dict or file needs model=...")
        batch = AgentBatch(load_model(model), _as_dict(result))
    ds = load_data(data, batch.model)
    if not 0 <= i < ds.n_sequences:
        raise FabdslError(f"plot_sequence: sequence {i} out of range (0 to "
                          f"{ds.n_sequences - 1})")
    if ds.actions is None:
        raise FabdslError("plot_sequence: the data have no actions")
    L = int(ds.lengths[i])
    obs, act = ds.observations[i:i + 1, :L], ds.actions[i:i + 1, :L]
    belief = batch.beliefs(obs, act)[0]
    values = batch.values
    order = np.argsort(values)
    lines = [(np.argmax(belief[:, order], axis=1), "-",
              {"color": "C3", "lw": 1, "label": "argmax b_t"})]
    if ds.states is not None:
        # true states are positions in the truth's list; draw them by value on the
        # fitted states' rows (nearest fitted value)
        true_vals = batch.model.values[np.asarray(ds.states[i, :L], dtype=int)]
        rows = np.abs(values[order][None, :] - true_vals[:, None]).argmin(axis=1)
        lines.append((rows, "o", {"color": "C1", "ms": 2.5, "label": "true state"}))
    return _sequence_figure(
        obs[0], act[0], belief, values, order, "b_t(k)", lines,
        title or f"model {batch.model.name!r}, sequence {i}: filtered belief b_t")


def _sequence_figure(obs, act, probs, values, order, colour_label: str, lines, title: str):
    """The two panels of `plot_sequence` and `plot_posterior`: one sequence's data over t,
    and a probability of each state at each step as an image with a colour bar.

    `obs` and `act` are (L, width) (`act` None without actions), `probs` (L, K); the
    image's rows are the states in `order` (their values' order, bottom to top), and
    `lines` are ``(rows (L,), format, style)`` drawn over it, rows counted in that
    order."""
    L = len(probs)
    t = np.arange(L)
    fig, (top, bottom) = new_figure(2, 1, figsize=(7.0, 5.0), sharex=True)
    for j in range(obs.shape[1]):
        top.plot(t, obs[:, j], ".-", color="C0", lw=0.8, ms=3,
                 label="observation" if j == 0 else None)
    if act is not None:
        for j in range(act.shape[1]):
            top.plot(t, act[:, j], ".-", color="C2", lw=0.8, ms=3,
                     label="action" if j == 0 else None)
    top.set_ylabel("value")
    top.legend(fontsize=7, loc="upper right")
    image = bottom.imshow(probs[:, order].T, aspect="auto", origin="lower", cmap="Greys",
                          vmin=0, vmax=1, interpolation="nearest",
                          extent=(-0.5, L - 0.5, -0.5, len(values) - 0.5))
    fig.colorbar(image, ax=bottom, label=colour_label, pad=0.01)
    bottom.set_yticks(range(len(values)), [f"{v:g}" for v in values[order]])
    for rows, fmt, style in lines:
        bottom.plot(t, rows, fmt, **style)
    bottom.set_ylabel("state value")
    bottom.set_xlabel("t")
    bottom.legend(fontsize=7, loc="upper right")
    fig.suptitle(title)
    return fig


def _matched_states(truth: np.ndarray, post: np.ndarray) -> np.ndarray:
    """For each step, the fitted state that holds most posterior mass over the steps whose
    true state is that step's: (L,) indices into the posterior's states."""
    mass = np.zeros((int(truth.max()) + 1, post.shape[1]))
    np.add.at(mass, truth, post)
    return mass.argmax(axis=1)[truth]


# ---- densities from the compiled model, for any family -----------------------------------------

def _decoder(result, model=None, what: str = "plot"):
    """A `fabdsl.inference.Decoder` of a FitResult, or of a result (dict or path) with its
    model."""
    from .inference import Decoder

    if isinstance(result, FitResult):
        return Decoder(result)
    if model is None:
        raise FabdslError(f"{what}: a result dict or file needs model=... (the model file "
                          f"it was fitted with)")
    return Decoder(model, result if isinstance(result, (dict, str, Path)) else
                   _as_dict(result))


def _family_of(decoder, role: str):
    fam = decoder.model.observation if role == "observation" else decoder.model.policy
    if fam is None:
        raise FabdslError(f"plot_densities: model {decoder.model.name!r} declares no "
                          f"{'action' if role == 'policy' else role}")
    reason = undrawable(fam)
    if reason is not None:
        raise FabdslError(f"plot_densities: the {role} family is not drawn: {reason}")
    return fam, decoder.params["emissions"][0 if role == "observation" else 1]


def undrawable(fam) -> str | None:
    """Why `plot_densities` cannot draw a compiled family, or None if it can."""
    from .compiler.linear import CompiledLinearGaussian

    if isinstance(fam, CompiledLinearGaussian):
        return "a LinearGaussian density depends on the step's features, not on the state alone"
    space = fam.variable.space
    if space.dim is not None and not space.discrete:
        return f"its space is {space.describe()}; only scalar densities are drawn"
    return None


def _grid(fam, values, params, seed: int = 0) -> np.ndarray:
    """Where to draw a real density: the 0.5 % to 99.5 % quantiles of draws from every
    state (any family with a sampler), else loc +- 4 scale, else [-5, 5]."""
    rng = np.random.default_rng(seed)
    K = len(values)
    try:
        idx = np.repeat(np.arange(K), 2000)
        rows = {k: np.asarray(v)[idx] for k, v in params.items()}
        draws = np.asarray(fam.sample(rng, values[idx], rows, None), dtype=float)[:, 0]
        lo, hi = np.nanquantile(draws, [0.005, 0.995])
        if np.nanmin(draws) >= 0:  # a family on [0, inf) (counts, scales): not below 0
            return np.linspace(0.0, hi + 0.1 * max(hi - lo, 1.0), 500)
    except Exception:  # noqa: BLE001 - a user family without a sampler, or a failing one
        if "loc" in params and "scale" in params:
            loc, scale = np.ravel(params["loc"]), np.ravel(params["scale"])
            lo, hi = float(np.min(loc - 4 * scale)), float(np.max(loc + 4 * scale))
        else:
            lo, hi = -5.0, 5.0
    pad = 0.1 * (hi - lo) if hi > lo else 1.0
    return np.linspace(lo - pad, hi + pad, 500)


def plot_densities(result, role: str = "policy", model=None, truth=None, ax=None):
    """Each state's observation or policy density, evaluated from the compiled
    log-density: any family (Normal, Laplace, mixtures, user families); a discrete space
    (Categorical) as grouped bars.

    Parameters
    ----------
    result
        A `FitResult`; or a result dict or path (or a parameter file), then with `model`.
    role
        ``"policy"`` or ``"observation"``.
    model
        The model the result was fitted with, when `result` is not a `FitResult`.
    truth
        Optional true parameters (a dict or a parameter file path) of the same model,
        drawn dashed (bars: hatched), in the colour of the fitted state of the same value
        when every true value is a fitted one, else in colours of their own.
    ax
        A matplotlib Axes to draw on; default a new figure.

    Returns
    -------
    matplotlib.axes.Axes
    """
    if role not in ("policy", "observation"):
        raise FabdslError(f"plot_densities: role {role!r}: expected 'policy' or 'observation'")
    fitted = _decoder(result, model, "plot_densities")
    fam, params = _family_of(fitted, role)
    space = fam.variable.space
    sets = [(fitted, params, "fitted")]
    if truth is not None:
        from .inference import Decoder

        true = Decoder(fitted.model, truth)
        sets.append((true, _family_of(true, role)[1], "true"))
    colour = _colours(sets)
    ax = _axes(ax)
    what = "π_k(a)" if role == "policy" else "p(o | k)"
    if space.discrete:
        cats = np.arange(space.n)
        n_bars = sum(d.n_states for d, _, _ in sets)
        width = 0.8 / n_bars
        b = 0
        for d, p, kind in sets:
            probs = np.exp(fam.log_density(cats[:, None].astype(float), d.state_values, p))
            for k, v in enumerate(d.state_values):
                style = {"color": colour[kind, float(v)]} if kind == "fitted" else \
                    {"facecolor": "none", "edgecolor": colour[kind, float(v)], "hatch": "//"}
                ax.bar(cats - 0.4 + (b + 0.5) * width, probs[:, k], width, label=
                       f"state {v:g} {kind}", **style)
                b += 1
        ax.set_xticks(cats)
        ax.set_xlabel("action a" if role == "policy" else "observation o")
        ax.set_ylabel(f"probability {what}")
    else:
        x = _grid(fam, fitted.state_values, params)
        for d, p, kind in sets:
            dens = np.exp(fam.log_density(x[:, None], d.state_values, p))
            for k, v in enumerate(d.state_values):
                ax.plot(x, dens[:, k], color=colour[kind, float(v)],
                        lw=1.8 if kind == "fitted" else 1.2,
                        ls="-" if kind == "fitted" else "--", label=f"state {v:g} {kind}")
        ax.set_xlabel("action a" if role == "policy" else "observation o")
        ax.set_ylabel(f"density {what}")
    family = getattr(getattr(fam, "family", None), "name", None) or type(fam).__name__
    ax.set_title(f"{role} of each state: {family} (K = {fitted.n_states}"
                 + ("" if truth is None else f"; true K = {sets[1][0].n_states}") + ")")
    ax.legend(fontsize=7)
    return ax


def _colours(sets) -> dict:
    """(kind, state value) -> colour. The truth's states share the colour of the fitted
    state of the same value when every true value is a fitted one (a model whose values
    mean something, such as the paper's); otherwise (values that are labels, as in an HMM
    after states were removed) the same value need not be the same state, so the truth
    gets colours of its own."""
    fitted = [float(v) for v in sets[0][0].state_values]
    out = {("fitted", v): f"C{i % 10}" for i, v in enumerate(fitted)}
    if len(sets) > 1:
        true = [float(v) for v in sets[1][0].state_values]
        shared = set(true) <= set(fitted)
        for i, v in enumerate(true):
            out["true", v] = out["fitted", v] if shared else f"C{(len(fitted) + i) % 10}"
    return out


def plot_transitions(result, ax=None):
    """The fitted transition probabilities as a heatmap with a colour bar: p(s_t = k |
    s_{t-1} = k') for a tabular family (one panel per previous action with
    ``by_action``), the vector λ for a nearest-rank family (a one-row heatmap).

    Parameters
    ----------
    result
        A `FitResult`, a result dict or the path of a result file.
    ax
        A matplotlib Axes to draw on (a tabular family by action needs a figure of its
        own: `ax` must then be None); default a new figure.

    Returns
    -------
    matplotlib.figure.Figure
    """
    d = _as_dict(result)
    trans = d["transition"]
    if "probs" not in trans:
        raise FabdslError(f"plot_transitions draws a tabular or nearest-rank transition; the "
                          f"{trans.get('family')} transition's probabilities change from step "
                          f"to step with its features")
    probs = np.asarray(trans["probs"], dtype=float)
    values = [f"{float(s['value']):g}" for s in d["states"]]
    if probs.ndim == 1:  # nearest-rank: lambda_j, the j-th nearest state value
        mats, titles = [probs[None, :]], ["nearest-rank λ_j"]
    elif probs.ndim == 2:
        mats, titles = [probs], ["p(s_t = k | s_{t-1} = k')"]
    else:
        mats = list(probs)
        titles = [f"previous action {a}: p(k | k', a)" for a in range(len(mats))]
    if ax is not None and len(mats) > 1:
        raise FabdslError("plot_transitions: a transition by action draws one panel per "
                          "action; leave ax=None")
    if ax is None:
        height = 2.4 if mats[0].shape[0] == 1 else 3.8
        fig, axes = new_figure(1, len(mats), figsize=(4.2 * len(mats) + 1.0, height),
                               squeeze=False)
        axes = list(axes[0])
    else:
        fig, axes = ax.figure, [ax]
    for a, mat, title in zip(axes, mats, titles, strict=True):
        image = a.imshow(mat, cmap="Blues", vmin=0, vmax=1, aspect="auto")
        for (r, c), v in np.ndenumerate(mat):
            a.text(c, r, f"{v:.2f}", ha="center", va="center", fontsize=7,
                   color="white" if v > 0.6 else "black")
        if mat.shape[0] == 1:
            a.set_yticks([])
            a.set_xticks(range(mat.shape[1]), [str(j + 1) for j in range(mat.shape[1])])
            a.set_xlabel("j (rank of the next state's distance to the target)")
        else:
            a.set_xticks(range(len(values)), values)
            a.set_yticks(range(len(values)), values)
            a.set_xlabel("to state k (value)")
            a.set_ylabel("from state k' (value)")
        a.set_title(title, fontsize=9)
        fig.colorbar(image, ax=a, label="probability", pad=0.02)
    fig.suptitle(f"transition ({trans.get('family', '?')}), K = {len(values)}")
    return fig


def plot_posterior(result, data, i: int = 0, model=None, title: str | None = None):
    """One sequence's data and its smoothed posterior p(s_t | the whole sequence) over
    time, with a colour bar and the Viterbi path; any model, with or without actions.

    Parameters
    ----------
    result
        A `FitResult`; or a result dict or path (or a parameter file), then with `model`.
    data
        A data file path, a dict of arrays or a `Dataset`.
    i
        The sequence to draw.
    model
        The model the result was fitted with, when `result` is not a `FitResult`.
    title
        Figure title (default names the model and the sequence).

    Returns
    -------
    matplotlib.figure.Figure
        Two panels: the observations (and actions) over t, and the posterior (states × t).
    """
    _matplotlib()
    decoder = _decoder(result, model, "plot_posterior")
    ds = decoder.data(data)
    if not 0 <= i < ds.n_sequences:
        raise FabdslError(f"plot_posterior: sequence {i} out of range (0 to "
                          f"{ds.n_sequences - 1})")
    one = ds.sequences(np.array([i]), f"sequence {i}")
    decoded = decoder.decode(one)
    L = int(one.lengths[0])
    post, path = decoded.smoothed[0, :L], decoded.map_states[0, :L]
    values = decoder.state_values
    order = np.argsort(values)
    rank = np.argsort(order)  # row of each state in the drawn order
    lines = [(rank[path], "-", {"color": "C3", "lw": 1, "label": "Viterbi path"})]
    if one.states is not None:
        # the data's states are positions in the simulator's list, whose labels need not
        # be the fitted states' (an HMM's values are only labels): each true state is drawn
        # on the row of the fitted state holding most of its posterior mass
        truth = np.asarray(one.states[0, :L], dtype=int)
        rows = rank[_matched_states(truth, post)]
        lines.append((rows, "o", {"color": "C1", "ms": 2.5,
                                  "label": "true state (matched by posterior mass)"}))
    act = None if one.actions is None else one.actions[0, :L]
    return _sequence_figure(
        one.observations[0, :L], act, post, values, order, "p(s_t = k | sequence)", lines,
        title or f"model {decoder.model.name!r}, sequence {i}: smoothed posterior")

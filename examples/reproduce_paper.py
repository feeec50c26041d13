"""Reproduce the paper's synthetic experiments (spec §6) and write docs/results.md.

Section 5.2: for each n·T (T = 30), `--trials` data sets (trial t simulates with seed t
from models/paper_synthetic.py and examples/paper_synthetic.truth.json) are fitted with
wFIC and FIC (models/paper_synthetic_mixture.py, K from 8, J ≤ 5) and with the BIC grid
(K 1..8 × J 1..5 with the mixture model, or K 1..8 with the single-Gaussian model under
``--bic-model single``). Each fit reports its selected K, its mean J over states, the mean
discounted reward of belief-driven agents in the true environment, and its seconds.
Section 5.1: one wFIC fit at n·T = 3000 gives the trace (Fig. 1) and the policy densities
against the truth (Fig. 2); a helicopter-style sequence (Fig. 3 middle) is drawn on data
simulated from models/helicopter.py.

    PYTHONPATH=. python examples/reproduce_paper.py            # the full protocol (long)
    PYTHONPATH=. python examples/reproduce_paper.py --quick    # 2 sizes, 2 trials (minutes)
    PYTHONPATH=. python examples/reproduce_paper.py --only offline   # issue 15's table

``--only offline`` runs the off-policy validation alone (docs/offline-evaluation.md): for
n·T in ``--offline-sizes`` and ``--offline-trials`` data sets each, the wFIC, FIC and BIC
policies (single-Gaussian model) judged from the logs by `fd.evaluate_offline` beside their
value in the true environment. Each data set's rows are appended to
``docs/offline_validation.jsonl`` as they are done, and a rerun skips the data sets already
there, so an interrupted run loses at most one data set; the table then replaces the
offline section of results.md.

``--quick`` also runs BIC with the single-Gaussian model: the K × J grid alone takes about
45 s per trial at n·T = 1500 on one core.

Needs matplotlib for the figures (pip install 'fabdsl[plot]'). Every output is written
atomically; ``--out`` (default docs) receives results.md, results.json and figures/.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # runnable from a checkout without installing fabdsl
    sys.path.insert(0, str(ROOT))

import fabdsl as fd  # noqa: E402
from fabdsl import baselines, plot  # noqa: E402
from fabdsl.io.atomic import write_atomic  # noqa: E402

MODEL = ROOT / "models" / "paper_synthetic.py"
MIXTURE = ROOT / "models" / "paper_synthetic_mixture.py"
TRUTH = ROOT / "examples" / "paper_synthetic.truth.json"
HELI = ROOT / "models" / "helicopter.py"
HELI_TRUTH = ROOT / "examples" / "helicopter_simulated.truth.json"
T = 30
METHODS = ("wfic", "fic", "bic")
LABEL = {"wfic": "wFIC", "fic": "FIC", "bic": "BIC"}

# spec §6, means of 10 trials: n·T -> (K, reward, J), each {method: value}
PUBLISHED = {
    1500: ((3.0, 3.2, 8.0, 3.98), (3.16, 3.06, 1.79, 1.69), (1.6, 2.1, 4.8)),
    3000: ((3.0, 3.1, 7.0, 3.85), (2.93, 2.56, 2.03, 2.14), (1.5, 2.3, 3.4)),
    6000: ((3.0, 3.0, 7.0, 3.98), (3.12, 2.32, 0.0, 2.11), (1.9, 2.0, 3.4)),
    9000: ((3.0, 3.0, 7.0, 4.05), (3.01, 2.26, 0.0, 2.02), (1.3, 1.3, 3.8)),
    12000: ((3.0, 3.0, 6.9, 3.76), (3.02, 2.94, 0.0, 2.53), (1.3, 2.0, 4.2)),
}


def mean_components(result: fd.FitResult) -> float:
    """Mean over the selected states of the chosen number of policy components J."""
    js = [s.get("complexity", {}).get("policy", {}).get("components", 1)
          for s in result.parameters()["states"]]
    return float(np.mean(js))


def fit_one(method: str, models: dict, data: dict, args, seed: int) -> tuple[fd.FitResult, float]:
    """One fit of `method`; returns it and its wall-clock seconds."""
    t0 = time.perf_counter()
    if method == "bic":
        bic_model = models["mixture"] if args.bic_model == "mixture" else models["single"]
        j_range = range(1, args.j_max + 1) if args.bic_model == "mixture" else None
        res = fd.fit_bic(bic_model, data, k_range=range(1, args.max_states + 1),
                         j_range=j_range, restarts=args.restarts, seed=seed)
    else:
        res = fd.fit(models["mixture_j"], data, criterion=method, max_states=args.max_states,
                     restarts=args.restarts, seed=seed, jobs=args.jobs)
    return res, time.perf_counter() - t0


def is_nested(grid: list) -> bool:
    """Whether the grid's ML log-likelihood never falls as K grows (at each J): what a
    nested family of models would give."""
    by_j: dict = {}
    for g in grid:
        by_j.setdefault(g.get("n_components", 1), []).append((g["n_states"],
                                                              g["log_likelihood"]))
    return all(np.all(np.diff([ll for _, ll in sorted(rows)]) >= -1e-6)
               for rows in by_j.values())


def run_trials(args, models: dict, log) -> list[dict]:
    rows = []
    for nT in args.sizes:
        n = nT // T
        for trial in range(1, args.trials + 1):
            sim = fd.simulate(models["single"], TRUTH, n=n, T=T, seed=trial)
            oracle = fd.evaluate_oracle(models["single"], TRUTH, n_agents=args.agents,
                                        n_steps=args.steps, seed=trial)
            for method in METHODS:
                res, seconds = fit_one(method, models, sim, args, seed=trial)
                ev = fd.evaluate(res, models["single"], TRUTH, n_agents=args.agents,
                                 n_steps=args.steps, seed=trial, model=res.model)
                row = {"nT": nT, "n": n, "trial": trial, "method": method,
                       "K": res.n_states, "J": mean_components(res), "reward": ev.mean,
                       "reward_stderr": ev.stderr, "oracle_reward": oracle.mean,
                       "seconds": seconds, "criterion_value": res.wfic}
                if res.grid is not None:
                    row["grid_nested"] = is_nested(res.grid)
                    row["grid"] = res.grid
                rows.append(row)
                log(f"n·T={nT:>5} trial {trial:>2} {LABEL[method]:>4}: K={res.n_states} "
                    f"J={row['J']:.2f} reward={ev.mean:.3f} ({seconds:.1f} s)")
    return rows


def figures(args, models: dict, figdir: Path, log) -> dict:
    """Section 5.1's single run (Figs. 1-2) and the simulated helicopter sequence (Fig. 3)."""
    out = {}
    sim = fd.simulate(models["single"], TRUTH, n=args.single_nt // T, T=T, seed=0)
    res = fd.fit(models["mixture_j"], sim, criterion="wfic", max_states=args.max_states,
                 restarts=args.restarts, seed=0, jobs=args.jobs)
    out["single"] = {"nT": args.single_nt, "K": res.n_states, "J": mean_components(res),
                     "seconds": res.seconds, "wfic": res.wfic,
                     "moves": [e["move"] for e in res.events if e.get("event") == "move"]}
    log(f"section 5.1: n·T={args.single_nt} wFIC K={res.n_states} J={out['single']['J']:.2f}")
    fig, ax = plot.new_figure(figsize=(7.0, 4.0))
    plot.plot_trace(res, ax=ax)
    plot.save_figure(fig, figdir / "fig1_trace.png")
    fig, ax = plot.new_figure(figsize=(7.0, 4.0))
    plot.plot_policies(res, fd.read_result(TRUTH, what="truth file"), ax=ax)
    plot.save_figure(fig, figdir / "fig2_policies.png")
    heli = fd.load_model(HELI)
    hsim = fd.simulate(heli, HELI_TRUTH, n=args.heli_n, T=100, seed=0)
    hres = fd.fit(heli, hsim, max_states=args.max_states, restarts=args.restarts, seed=0,
                  jobs=args.jobs)
    out["helicopter"] = {"K": hres.n_states, "n": args.heli_n, "T": 100,
                         "seconds": hres.seconds}
    log(f"helicopter (simulated): K={hres.n_states}")
    fig = plot.plot_sequence(hres, hsim, i=0, title=(
        f"SIMULATED helicopter-style data (models/helicopter.py, fitted K = {hres.n_states}): "
        f"sequence 0"))
    plot.save_figure(fig, figdir / "fig3_helicopter_sequence.png")
    return out


# ---- the report -----------------------------------------------------------------------------

def _means(rows, nT, method, key) -> float:
    vals = [r[key] for r in rows if r["nT"] == nT and r["method"] == method]
    return float(np.mean(vals)) if vals else float("nan")


def _table(rows, sizes, key, fmt, extra=None) -> list[str]:
    head = "| n·T | " + " | ".join(LABEL[m] for m in METHODS) + (
        f" | {extra[0]} |" if extra else " |")
    lines = [head, "|---" * (len(METHODS) + 1 + bool(extra)) + "|"]
    for nT in sizes:
        cells = [format(_means(rows, nT, m, key), fmt) for m in METHODS]
        if extra:
            cells.append(format(_means(rows, nT, "wfic", extra[1]), fmt))
        lines.append(f"| {nT} | " + " | ".join(cells) + " |")
    return lines


def _published() -> list[str]:
    """The table of spec §6, with its numbers as printed there."""
    def cell(vals):
        return " / ".join(f"{v:.2f}" if round(v, 1) != v else f"{v:.1f}" for v in vals)
    lines = ["| n·T | selected K: wFIC / FIC / BIC / iPOMDP | reward: wFIC / FIC / BIC / iPOMDP "
             "| selected J: wFIC / FIC / BIC |", "|---|---|---|---|"]
    for nT, (k, r, j) in PUBLISHED.items():
        lines.append(f"| {nT} | {cell(k)} | {cell(r)} | {cell(j)} |")
    return lines


def discussion(rows, sizes, extra) -> list[str]:
    """Observations computed from the run, then the likely reasons for the differences."""
    def frac(method, pred):
        sel = [r for r in rows if r["method"] == method]
        return sum(pred(r) for r in sel), len(sel)

    lines = []
    paper_k = {"wfic": "3.0 at every size", "fic": "3.0-3.2", "bic": "6.9-8.0"}
    for m in METHODS:
        hit, tot = frac(m, lambda r: r["K"] == 3)
        lines.append(f"* {LABEL[m]} selected the true K = 3 in {hit} of {tot} fits, mean K "
                     f"{np.mean([r['K'] for r in rows if r['method'] == m]):.2f} (paper's "
                     f"means: {paper_k[m]}).")
    bic = [r for r in rows if r["method"] == "bic"]
    nested = sum(r.get("grid_nested", False) for r in bic)
    bic_k = np.mean([r["K"] for r in bic]) if bic else float("nan")
    if nested < len(bic):
        lines.append(
            f"* In {len(bic) - nested} of {len(bic)} BIC fits the ML log-likelihood of the "
            f"grid *fell* somewhere as K grew (at fixed J): the grid is not nested. With "
            f"nearest-rank transitions and the known observation N(o; s, 1), a model with "
            f"more states is not a superset of one with fewer (an extra state changes where "
            f"the transitions go), so a larger K loses likelihood as well as paying the "
            f"penalty. Our BIC's mean selected K is {bic_k:.2f}, where the paper's BIC picked "
            f"6.9-8; the paper does not say how its BIC fits were run, and its numbers "
            f"suggest a nested family or fits that reached higher likelihoods at large K.")
    else:
        lines.append(f"* Every BIC grid's log-likelihood rose with K (nested here); our "
                     f"BIC's mean selected K is {bic_k:.2f} against the paper's 6.9-8.")
    rw = {m: np.mean([r["reward"] for r in rows if r["method"] == m]) for m in METHODS}
    order = sorted(METHODS, key=lambda m: -rw[m])
    lines.append(
        "* Mean reward over all sizes: " + ", ".join(f"{LABEL[m]} {rw[m]:.3f}" for m in METHODS)
        + f" (order {' > '.join(LABEL[m] for m in order)}; the true state-conditional policy, "
        f"which sees the state, gets {np.mean([r['oracle_reward'] for r in rows]):.3f}). "
        "The paper's order is wFIC > FIC > BIC. Our absolute rewards are not comparable to "
        "its: they depend on λ and β, which the paper does not give (we use λ = (0.6, 0.3, "
        "0.1), β = 0.9), and on the evaluation's "
        f"{extra['agents']} agents × {extra['steps']} steps.")
    jw = {m: np.mean([r["J"] for r in rows if r["method"] == m]) for m in METHODS}
    lines.append(
        "* Mean selected J: " + ", ".join(f"{LABEL[m]} {jw[m]:.2f}" for m in METHODS)
        + " (true J = 1; paper: wFIC 1.3-1.9, FIC 1.3-2.3, BIC 3.4-4.8). Under wFIC a state's "
        "policy is the reward-weighted fit, so extra components can pay off under wFIC even "
        "when the behaviour policy is a single Gaussian.")
    lines.append(
        "* Search: the paper follows one FAB shrinkage path per run; fabdsl adds delete moves "
        "(of states and of mixture components) and component merge moves after each "
        "converged path, keeping a move only when it raises the criterion "
        "(docs/algorithm.md). They remove redundant states and components that a single "
        "path keeps, which is a likely reason for our FIC's K and J being at or below the "
        "paper's.")
    lines.append(
        f"* Time: a wFIC fit takes {_means(rows, sizes[0], 'wfic', 'seconds'):.1f} s at "
        f"n·T = {sizes[0]} and {_means(rows, sizes[-1], 'wfic', 'seconds'):.1f} s at "
        f"n·T = {sizes[-1]} here (restarts {extra['restarts']}), against the paper's "
        f"~20 s on unstated hardware.")
    if extra["quick"]:
        lines.append("* This is a **quick run** (fewer sizes, trials and agents): its means "
                     "are noisy and are not the protocol's.")
    return lines


def report(rows, sizes, extra, figs) -> str:
    sec_rows = [f"| {nT} | " + " | ".join(f"{_means(rows, nT, m, 'seconds'):.1f}"
                                          for m in METHODS) + " | ~20 (wFIC, FIC) |"
                for nT in sizes]
    bic_desc = (f"the mixture model over K 1..{extra['max_states']} × J 1..{extra['j_max']}"
                if extra["bic_model"] == "mixture"
                else "the single-Gaussian model (paper_synthetic.py) over K "
                     f"1..{extra['max_states']}")
    s = figs["single"]
    lines = [
        "# Reproducing the paper's synthetic experiments",
        "",
        "Written by `examples/reproduce_paper.py`"
        + (" **--quick**" if extra["quick"] else "") + f" on {extra['date']}.",
        f"Machine: {extra['machine']}. Total time {extra['total_seconds']:.0f} s.",
        "",
        "## Protocol (spec §6, sections 5.1-5.2)",
        "",
        f"* n·T ∈ {{{', '.join(map(str, sizes))}}}, T = {T}, {extra['trials']} trial(s) per "
        f"size; trial t simulates with seed t from `models/paper_synthetic.py` and "
        f"`examples/paper_synthetic.truth.json` (true K = 3, J = 1, λ = (0.6, 0.3, 0.1), "
        f"β = 0.9: the paper gives neither λ nor β).",
        f"* wFIC and FIC: `fd.fit` with `models/paper_synthetic_mixture.py` from K = "
        f"{extra['max_states']} (J ≤ {extra['j_max']}), restarts {extra['restarts']}, delete "
        f"moves on (the default).",
        f"* BIC: `fd.fit_bic` with {bic_desc}, restarts {extra['restarts']}.",
        f"* Reward: `fd.evaluate`, {extra['agents']} belief-driven agents × {extra['steps']} "
        f"steps in the true environment, mean discounted reward Σ β^(t-1) r(s_t, a_t).",
        "* Each cell is the mean over trials.",
        "",
        "## Table 1: selected K (true K = 3)",
        "",
        *_table(rows, sizes, "K", ".2f"),
        "",
        "## Table 2: mean discounted reward",
        "",
        *_table(rows, sizes, "reward", ".3f", ("true policy (sees the state)",
                                               "oracle_reward")),
        "",
        "## Table 3: selected J (mean over states; true J = 1)",
        "",
        *_table(rows, sizes, "J", ".2f"),
        *(["", "BIC's J is 1 by construction here: its grid used the single-Gaussian model "
           "(`--bic-model single`), so this column says nothing about BIC's choice of J."]
          if extra["bic_model"] == "single" else []),
        "",
        "## Seconds per fit",
        "",
        "| n·T | wFIC | FIC | BIC (whole grid) | paper |",
        "|---|---|---|---|---|",
        *sec_rows,
        "",
        "## The published tables (means of 10 trials)",
        "",
        "iPOMDP: not reimplemented.",
        "",
        *_published(),
        "",
        "## Figures",
        "",
        f"Section 5.1's single run (n·T = {s['nT']}, seed 0, wFIC, mixture model): selected "
        f"K = {s['K']}, mean J = {s['J']:.2f}, accepted moves: "
        f"{'; '.join(s['moves']) or 'none'}.",
        "",
        "![wFIC and K over the iterations](figures/fig1_trace.png)",
        "",
        "*Fig. 1: wFIC and K over the iterations of the kept path; triangles mark accepted "
        "moves.*",
        "",
        "![policy densities](figures/fig2_policies.png)",
        "",
        "*Fig. 2: the fitted policy density of each state (solid) against the truth "
        "(dashed).*",
        "",
        "![helicopter-style sequence](figures/fig3_helicopter_sequence.png)",
        "",
        f"*Fig. 3 (middle): **simulated** data from `models/helicopter.py` with "
        f"`examples/helicopter_simulated.truth.json` (the recorded flights are not "
        f"redistributable); fitted K = {figs['helicopter']['K']} (true 4). Top: observation "
        f"and action; bottom: the filtered belief b_t, its argmax and the true state.*",
        "",
        "## Discussion",
        "",
        *discussion(rows, sizes, extra),
        "",
    ]
    return "\n".join(lines)


# ---- issue 15: judging the policies from the logs alone ----------------------------------

OFFLINE_BEGIN = "<!-- offline-evaluation: written by reproduce_paper.py --only offline -->"
OFFLINE_END = "<!-- end offline-evaluation -->"


def offline_trial(models: dict, nT: int, trial: int, args) -> list[dict]:
    """One data set of the offline validation: three policies, every estimator, the truth."""
    from fabdsl import offline
    from fabdsl.offline import ESTIMATORS

    single = models["single"]
    n = nT // T
    logs = fd.simulate(single, TRUTH, n=n, T=T, seed=trial, record_rewards=True,
                       record_propensities=True)
    # fitted on the data the main protocol fits (no recorded rewards, which would change
    # wFIC's weights); the rewards and propensities are the logger's, for the estimators
    train = {k: v for k, v in logs.items() if k not in ("rewards", "propensities")}
    fits = {}
    for method in METHODS:
        t0 = time.perf_counter()
        if method == "bic":
            fits[method] = fd.fit_bic(single, train, k_range=range(1, args.max_states + 1),
                                      seed=trial)
        else:
            fits[method] = fd.fit(single, train, criterion=method,
                                  max_states=args.max_states, seed=trial)
        fits[method].seconds = time.perf_counter() - t0
    # the model-based interval's refits of the behaviour (FIC) model, shared by the policies
    refits = offline.bootstrap_refits(fits["fic"], logs, args.offline_model_boot, seed=trial)
    rows = []
    for method, res in fits.items():
        truth = fd.evaluate(res, single, TRUTH, n_agents=args.offline_truth_agents,
                            n_steps=T, seed=trial, model=res.model)
        t0 = time.perf_counter()
        with __import__("warnings").catch_warnings():
            __import__("warnings").simplefilter("ignore")
            ev = fd.evaluate_offline(res, logs, behaviour=fits["fic"], seed=trial,
                                     n_boot=args.offline_boot, n_episodes=2000,
                                     n_rollouts=args.offline_rollouts, model_boot=refits)
        est = {name: {"value": e.value, "lo": e.interval[0], "hi": e.interval[1],
                      "ess_min": e.ess_min} for name, e in ev.estimates.items()}
        assert set(est) == set(ESTIMATORS)
        rows.append({"nT": nT, "n": n, "trial": trial, "method": method, "K": res.n_states,
                     "seed": trial,
                     "behaviour_K": fits["fic"].n_states, "true_value": truth.mean,
                     "true_stderr": truth.stderr, "truth_agents": truth.n_agents,
                     "fit_seconds": res.seconds, "offline_seconds": time.perf_counter() - t0,
                     "estimates": est})
    return rows


def run_offline(args, models: dict, log) -> list[dict]:
    """Every (n·T, trial) of the offline validation, resumable through the JSONL file."""
    path = Path(args.offline_jsonl)
    rows = []
    if path.exists():
        rows = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()
                if line.strip()]
    done = {(r["nT"], r["trial"]) for r in rows}
    for nT in args.offline_sizes:
        for trial in range(1, args.offline_trials + 1):
            if (nT, trial) in done:
                continue
            t0 = time.perf_counter()
            new = offline_trial(models, nT, trial, args)
            # one line per row, appended and flushed: a partial run keeps its data sets
            with open(path, "a", encoding="utf-8") as fh:
                fh.write("".join(json.dumps(r) + "\n" for r in new))
                fh.flush()
                os.fsync(fh.fileno())
            rows += new
            log(f"offline n·T={nT:>5} trial {trial:>2}: "
                + ", ".join(f"{LABEL[r['method']]} true {r['true_value']:.3f} dr "
                            f"{r['estimates']['dr']['value']:.3f}" for r in new)
                + f" ({time.perf_counter() - t0:.0f} s)")
    return rows


def offline_stats(rows: list[dict], estimator: str) -> dict:
    """Bias, RMSE, mean interval width and coverage of one estimator over `rows`."""
    err = np.array([r["estimates"][estimator]["value"] - r["true_value"] for r in rows])
    lo = np.array([r["estimates"][estimator]["lo"] for r in rows])
    hi = np.array([r["estimates"][estimator]["hi"] for r in rows])
    truth = np.array([r["true_value"] for r in rows])
    return {"bias": float(err.mean()), "rmse": float(np.sqrt(np.mean(err**2))),
            "width": float(np.mean(hi - lo)),
            "coverage": float(np.mean((lo <= truth) & (truth <= hi))), "n": len(rows)}


def offline_section(rows: list[dict], settings: dict) -> list[str]:
    """The offline validation's part of results.md."""
    from fabdsl.offline import ESTIMATORS

    if not rows:
        return []
    sizes = sorted({r["nT"] for r in rows})
    trials = {nT: len({r["trial"] for r in rows if r["nT"] == nT}) for nT in sizes}
    lines = [
        OFFLINE_BEGIN,
        "## Judging the policies from the logs alone (off-policy evaluation, issue 15)",
        "",
        f"`examples/reproduce_paper.py --only offline`. For each n·T, data sets 1..N "
        f"({', '.join(f'n·T = {k}: {v}' for k, v in trials.items())}) are simulated with seed "
        f"t as in Table 1 (T = {T}), with the logger's rewards and propensities recorded. "
        f"**All three policies are fits of the single-Gaussian model** "
        f"(`models/paper_synthetic.py`; wFIC and FIC from K = 8, BIC over K 1..8), not the "
        f"mixture model of Tables 1-3 (30-47 s per fit). Each is judged by "
        f"`fd.evaluate_offline` with the FIC fit of the same logs as the behaviour model "
        f"(bootstrap {settings['offline_boot']} replicates over sequences, "
        f"{settings['offline_rollouts']} rollouts per step for Q̂; the model-based interval "
        f"from {settings['offline_model_boot']} ML refits of the behaviour model at its K on "
        f"resampled sequences, 2000 simulated episodes each; seed t), and its true value "
        f"is `fd.evaluate` over the same "
        f"horizon (T = {T}) and start distribution with {settings['offline_truth_agents']} "
        f"agents (standard error about "
        f"{np.mean([r['true_stderr'] for r in rows]):.3f}). Bias and RMSE are of the estimate "
        f"minus the true value; width is the mean width of the 95 % interval; coverage is "
        f"the share of data sets whose interval holds the true value.",
        "",
    ]
    for nT in sizes:
        lines += [f"### n·T = {nT}", "",
                  "| estimator | propensities | policy | bias | RMSE | width | coverage |",
                  "|---|---|---|---|---|---|---|"]
        for name, (label, needs, valid) in ESTIMATORS.items():
            for method in METHODS:
                sel = [r for r in rows if r["nT"] == nT and r["method"] == method]
                st = offline_stats(sel, name)
                shown = label if valid else f"**{label}**"
                lines.append(f"| {shown} | {'recorded' if needs else 'not used'} | "
                             f"{LABEL[method]} | {st['bias']:+.3f} | {st['rmse']:.3f} | "
                             f"{st['width']:.3f} | {st['coverage']:.0%} |")
        lines.append("")
    lines += ["Over every policy and size:", "",
              "| estimator | bias | RMSE | width | coverage |", "|---|---|---|---|---|"]
    for name, (_, _, valid) in ESTIMATORS.items():
        st = offline_stats(rows, name)
        shown = name if valid else f"**{name}** (negative control)"
        lines.append(f"| {shown} | {st['bias']:+.3f} | {st['rmse']:.3f} | {st['width']:.3f} | "
                     f"{st['coverage']:.0%} |")
    secs = np.mean([r["offline_seconds"] for r in rows])
    # the bar: an interval that covers in at least 90 % of the data sets, at every size
    meets = [name for name, (_, _, valid) in ESTIMATORS.items() if valid and all(
        offline_stats([r for r in rows if r["nT"] == nT], name)["coverage"] >= 0.9
        for nT in sizes)]
    widths = "; ".join(
        f"`{name}`: " + ", ".join(
            f"{offline_stats([r for r in rows if r['nT'] == nT], name)['coverage']:.0%} "
            f"covered, width {offline_stats([r for r in rows if r['nT'] == nT], name)['width']:.3f}"
            f" at n·T = {nT}" for nT in sizes) for name in meets)
    lines += ["", f"Mean seconds per `evaluate_offline` call (every estimator, the refits "
                  f"made once per data set): {secs:.1f}.", "",
              "**The bar** (a valid estimator whose interval covers the true value in at "
              "least 90 % of the data sets at every size): "
              + (f"met by {widths}." if meets else "met by no estimator.")
              + " The three policies of a data set share its logs (and FIC's and BIC's fits "
                "are nearly the same model), so a size's cases are 20 data sets, not 60: a "
                "coverage near 90 % has a standard error of about 7 points. "
                "docs/offline-evaluation.md explains each row and the default.",
              OFFLINE_END]
    return lines


def splice_offline(text: str, section: list[str]) -> str:
    """results.md with its offline section replaced (or appended)."""
    block = "\n".join(section)
    if OFFLINE_BEGIN in text and OFFLINE_END in text:
        head, rest = text.split(OFFLINE_BEGIN, 1)
        tail = rest.split(OFFLINE_END, 1)[1]
        return head + block + tail
    return text.rstrip("\n") + "\n\n" + block + "\n"


def _write_text(path: Path, text: str) -> None:
    write_atomic(path, lambda fh: fh.write(text.encode()), what="report")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="n·T 1500 and 3000, 2 trials, 50 agents, BIC with the single "
                        "Gaussian (a few minutes)")
    p.add_argument("--out", default=str(ROOT / "docs"), metavar="DIR",
                   help="folder for results.md, results.json and figures/ (default docs)")
    p.add_argument("--sizes", type=int, nargs="+", metavar="NT", help="values of n·T")
    p.add_argument("--trials", type=int, metavar="N", help="trials per size (default 10)")
    p.add_argument("--agents", type=int, metavar="N", help="agents per evaluation (100)")
    p.add_argument("--steps", type=int, default=100, metavar="T", help="steps per agent")
    p.add_argument("--restarts", type=int, default=1, metavar="R")
    p.add_argument("--jobs", type=int, default=1, metavar="J", help="processes per fit")
    p.add_argument("--max-states", type=int, default=8, metavar="K",
                   help="K to start from, and BIC's largest K (default 8)")
    p.add_argument("--j-max", type=int, default=5, metavar="J",
                   help="most mixture components per state (default 5)")
    p.add_argument("--bic-model", choices=["mixture", "single"],
                   help="BIC over K × J with the mixture model (default), or over K with the "
                        "single Gaussian (about 40 times faster; the default with --quick)")
    p.add_argument("--single-nt", type=int, default=3000, metavar="NT",
                   help="n·T of section 5.1's single run (default 3000)")
    p.add_argument("--from-json", metavar="JSON", help=argparse.SUPPRESS)  # rewrite the
    # report from an earlier run's results.json (the report's text changed, not the fits)
    p.add_argument("--only", choices=["offline"],
                   help="run one section alone: 'offline' is the off-policy validation")
    p.add_argument("--offline-sizes", type=int, nargs="+", default=[1500, 6000], metavar="NT")
    p.add_argument("--offline-trials", type=int, default=20, metavar="N")
    p.add_argument("--offline-boot", type=int, default=500, metavar="B")
    p.add_argument("--offline-rollouts", type=int, default=8, metavar="M")
    p.add_argument("--offline-model-boot", type=int, default=50, metavar="B",
                   help="refits of the behaviour model for the model-based interval")
    p.add_argument("--offline-truth-agents", type=int, default=5000, metavar="N")
    p.add_argument("--offline-jsonl", default=str(ROOT / "docs" / "offline_validation.jsonl"),
                   metavar="JSONL", help="the offline rows, appended as they are done")
    p.add_argument("--heli-n", type=int, default=20, metavar="N",
                   help="simulated helicopter sequences of 100 steps (default 20)")
    return p


def offline_settings(args) -> dict:
    return {"offline_boot": args.offline_boot, "offline_rollouts": args.offline_rollouts,
            "offline_model_boot": args.offline_model_boot,
            "offline_truth_agents": args.offline_truth_agents}


def keep_offline(text: str, args) -> str:
    """A rewritten results.md keeps the offline section of the rows already computed."""
    path = Path(args.offline_jsonl)
    if not path.exists():
        return text
    rows = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()
            if line.strip()]
    return splice_offline(text, offline_section(rows, offline_settings(args)))


def main_offline(args) -> int:
    """`--only offline`: the validation rows, then the section spliced into results.md."""
    bad = [nT for nT in args.offline_sizes if nT < T or nT % T]
    if bad:
        raise fd.FabdslError(f"n·T must be a positive multiple of T = {T}, got {bad}")
    models = {"single": fd.load_model(MODEL)}
    rows = run_offline(args, models, lambda msg: print(msg, flush=True))
    out = Path(args.out) / "results.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    text = out.read_text(encoding="utf-8") if out.exists() else ""
    _write_text(out, splice_offline(text, offline_section(rows, offline_settings(args))))
    print(f"wrote the offline section of {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.only == "offline":
        return main_offline(args)
    if args.from_json:
        saved = json.loads(Path(args.from_json).read_text(encoding="utf-8"))
        _write_text(Path(args.out) / "results.md", keep_offline(report(
            saved["fits"], saved["sizes"], saved["settings"], saved["figures"]), args))
        return 0
    args.sizes = args.sizes or ([1500, 3000] if args.quick else [1500, 3000, 6000, 9000, 12000])
    args.trials = args.trials or (2 if args.quick else 10)
    args.agents = args.agents or (50 if args.quick else 100)
    # the K × J BIC grid is 40 ML fits per trial, ~45 s at n·T = 1500 on one core: --quick
    # would not fit in five minutes with it
    args.bic_model = args.bic_model or ("single" if args.quick else "mixture")
    bad = [nT for nT in args.sizes + [args.single_nt] if nT < T or nT % T]
    if bad:
        raise fd.FabdslError(f"n·T must be a positive multiple of T = {T}, got {bad}")
    out = Path(args.out)
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    plot._matplotlib()  # fail before the long part if matplotlib is missing

    def log(msg):
        print(msg, flush=True)

    started = time.perf_counter()
    mixture = fd.load_model(MIXTURE)
    models = {"single": fd.load_model(MODEL), "mixture": mixture,
              "mixture_j": mixture if args.j_max == 5 else
              baselines.with_max_components(mixture, args.j_max)}
    figs = figures(args, models, figdir, log)
    rows = run_trials(args, models, log)
    total = time.perf_counter() - started
    extra = {"quick": args.quick, "trials": args.trials, "agents": args.agents,
             "steps": args.steps, "restarts": args.restarts, "max_states": args.max_states,
             "j_max": args.j_max, "bic_model": args.bic_model, "total_seconds": total,
             "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
             "machine": f"{platform.platform()}, {os.cpu_count()} CPUs, "
                        f"{platform.processor() or platform.machine()}, Python "
                        f"{platform.python_version()}, numpy {np.__version__}"}
    _write_text(out / "results.json", json.dumps(
        {"settings": extra, "sizes": args.sizes, "figures": figs, "fits": rows}, indent=1))
    _write_text(out / "results.md", keep_offline(report(rows, args.sizes, extra, figs), args))
    log(f"wrote {out / 'results.md'} ({total:.0f} s)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except fd.FabdslError as exc:
        print(f"reproduce_paper: error: {exc}", file=sys.stderr)
        sys.exit(2)

"""Model selection at small data (issue 16): how often each method selects the true K.

For a Gaussian HMM (`models/gaussian_hmm.py`), a Poisson HMM (`models/poisson_hmm.py`)
and the paper's POMDP (`models/paper_synthetic.py`), all with K* = 3, at n·T from 100 to
2000 (sequences of T = 20 steps), 10 seeded data sets per cell:

* fabdsl FIC (``criterion="fic"``, from K = 6, delete moves);
* fabdsl BIC (``criterion="bic"``: maximum-likelihood EM at each K = 1..6);
* with ``--value-sets`` (the POMDP only), fabdsl's BIC over FIC's own model space: the
  POMDP's states carry values, FIC's delete moves keep any subset of 1..6, while the BIC
  grid fits the values 1..K only; this fits every non-empty subset by maximum likelihood
  (63 fits) and keeps the best BIC;
* with ``--fic-grid`` (the POMDP only), FIC over the BIC grid's model space: the values
  1..K for each K, each a FAB fit without search moves, the best FIC kept;
* hmmlearn's BIC (HMMs only): `GaussianHMM` / `PoissonHMM` at each K = 1..6, its EM
  started from uniform start and transition probabilities (its default Dirichlet starts
  fall into local optima, issue 16), emission starts from its k-means, best of the
  restarts by log-likelihood, scored with hmmlearn's own `bic`.

The HMM data are simulated here with numpy (independently of fabdsl), the POMDP's with
`fd.simulate`. Each fabdsl fit also records its selected states' occupancies against the
support floor (`fabdsl.engine.criterion`), and the run fails if any lies below it.

    PYTHONPATH=. python benchmarks/small_data.py                 # the table of docs/results.md
    PYTHONPATH=. python benchmarks/small_data.py --sizes 100 200 --datasets 3 --jobs 2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
K_TRUE, K_MAX, T_STEPS = 3, 6, 20
MODELS = {"gaussian": ROOT / "models/gaussian_hmm.py", "poisson": ROOT / "models/poisson_hmm.py",
          "pomdp": ROOT / "models/paper_synthetic.py"}
GAUSS = {"loc": [-2.0, 0.0, 2.5], "scale": [0.5, 0.7, 0.6]}  # examples/gaussian_hmm.truth.json
POISSON_RATES = [1.0, 5.0, 12.0]
TRANS = np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.15, 0.15, 0.7]])
START = np.array([0.5, 0.3, 0.2])


def hmm_states(rng: np.random.Generator, n: int, T: int) -> np.ndarray:
    """(n, T) state paths of the three-state chain, vectorised over sequences."""
    s = np.empty((n, T), dtype=int)
    s[:, 0] = (rng.random(n)[:, None] > np.cumsum(START)).sum(axis=1)
    cum = np.cumsum(TRANS, axis=1)
    for t in range(1, T):  # a loop over steps, each over all sequences
        s[:, t] = np.minimum((rng.random(n)[:, None] > cum[s[:, t - 1]]).sum(axis=1), 2)
    return s


def simulate(kind: str, nT: int, seed: int) -> dict:
    """One data set of n·T = `nT` steps (n = nT / 20 sequences of 20 steps)."""
    n = nT // T_STEPS
    rng = np.random.default_rng([seed, nT, list(MODELS).index(kind)])
    if kind == "pomdp":
        import fabdsl as fd

        return fd.simulate(str(MODELS[kind]), str(ROOT / "examples/paper_synthetic.truth.json"),
                           n=n, T=T_STEPS, seed=int(rng.integers(2**31)))
    s = hmm_states(rng, n, T_STEPS)
    if kind == "gaussian":
        obs = rng.normal(np.take(GAUSS["loc"], s), np.take(GAUSS["scale"], s))
    else:
        obs = rng.poisson(np.take(POISSON_RATES, s)).astype(float)
    return {"observations": obs}


def fabdsl_fit(kind: str, data: dict, criterion: str, restarts: int, seed: int) -> dict:
    """Selected K and the selected states' occupancy against their support floor."""
    import fabdsl as fd

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fd.fit(str(MODELS[kind]), data, criterion=criterion, max_states=K_MAX,
                     restarts=restarts, seed=seed)
    from fabdsl.baselines import n_parameters

    occ = np.array([s["occupancy"] for s in res.to_dict()["states"]])
    D = n_parameters(res.model, res.states, res.params)
    return {"K": res.n_states, "values": res.state_values.tolist(), "occupancy": occ.tolist(),
            "min_occupancy_over_floor": float(occ.min() / state_floor(res.model, res.n_states)),
            # BIC of the selected model itself: FIC's and BIC's choices on one scale
            "bic": res.train_log_likelihood - 0.5 * D * np.log(res.data_info["n_steps"])}


def state_floor(compiled, K: int) -> float:
    """The largest support floor of a state's blocks (observation, policy, transition row)
    at K states: N_k must reach it (each block's own count is at most N_k)."""
    import sympy as sp

    from fabdsl.compiler.family import K_SYMBOL
    from fabdsl.engine.criterion import support_floor

    counts = compiled.counts()
    D = max(int(sp.sympify(counts[key]).subs(K_SYMBOL, K))
            for key in ("observation", "policy", "transition") if key in counts)
    return max(float(support_floor(D)), 1e-12)


def bic_over_value_sets(kind: str, data: dict, restarts: int, seed: int) -> dict:
    """BIC maximised over every non-empty subset of the state values 1..K_MAX: the model
    space of FIC's search (survivors keep their values), each subset an ML fit."""
    import copy
    import itertools
    import runpy

    import fabdsl as fd
    from fabdsl.baselines import n_parameters

    declared = runpy.run_path(str(MODELS[kind]))["model"]
    best = {"bic": -np.inf}
    for K in range(1, K_MAX + 1):
        for values in itertools.combinations(range(1, K_MAX + 1), K):
            decl = copy.copy(declared)
            decl.states = fd.States(max=K, values=tuple(float(v) for v in values))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = fd.fit(fd.load_model(decl), data, criterion="ml", restarts=restarts,
                             seed=seed)
            D = n_parameters(res.model, res.states, res.params)
            bic = res.train_log_likelihood - 0.5 * D * np.log(res.data_info["n_steps"])
            if bic > best["bic"]:
                best = {"K": K, "values": list(values), "bic": float(bic)}
    return best


def fic_over_grid(kind: str, data: dict, restarts: int, seed: int) -> dict:
    """FIC maximised over BIC's grid (the values 1..K, K = 1..K_MAX): each a FAB fit from
    those states, without search moves (its shrinkage may still remove states), the best
    FIC kept: FIC and BIC compared on one model space."""
    import copy
    import runpy

    import fabdsl as fd

    declared = runpy.run_path(str(MODELS[kind]))["model"]
    best = {"fic": -np.inf}
    for K in range(1, K_MAX + 1):
        decl = copy.copy(declared)
        decl.states = fd.States(max=K, values=tuple(float(v) for v in range(1, K + 1)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = fd.fit(fd.load_model(decl), data, criterion="fic", restarts=restarts,
                         seed=seed, moves=False)
        if res.wfic > best["fic"]:
            best = {"K": res.n_states, "values": res.state_values.tolist(),
                    "fic": float(res.wfic)}
    return best


def hmmlearn_bic(kind: str, data: dict, restarts: int, seed: int) -> dict:
    """hmmlearn's BIC over K = 1..6, EM from uniform start and transition probabilities."""
    from hmmlearn import hmm

    obs = data["observations"]
    X = obs.reshape(-1, 1)
    lengths = [obs.shape[1]] * obs.shape[0]
    best_k, best_bic = None, np.inf
    for K in range(1, K_MAX + 1):
        best_ll, best_model = -np.inf, None
        for r in range(restarts):
            rs = np.random.RandomState(seed * 100 + 10 * K + r)
            if kind == "gaussian":
                m = hmm.GaussianHMM(K, covariance_type="diag", n_iter=100,
                                    random_state=rs, init_params="mc")
            else:
                m = hmm.PoissonHMM(K, n_iter=100, random_state=rs, init_params="l")
            m.startprob_ = np.full(K, 1.0 / K)
            m.transmat_ = np.full((K, K), 1.0 / K)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                m.fit(X, lengths)
                ll = m.score(X, lengths)
            if np.isfinite(ll) and ll > best_ll:
                best_ll, best_model = ll, m
        bic = best_model.bic(X, lengths)
        if bic < best_bic:
            best_k, best_bic = K, bic
    return {"K": best_k}


def run_cell(kind: str, nT: int, seed: int, restarts: int, value_sets: bool = False,
             grid: bool = False) -> dict:
    data = simulate(kind, nT, seed)
    t0 = time.perf_counter()
    out = {"model": kind, "nT": nT, "seed": seed,
           "fic": fabdsl_fit(kind, data, "fic", restarts, seed),
           "bic": fabdsl_fit(kind, data, "bic", restarts, seed)}
    if kind != "pomdp":
        out["hmmlearn"] = hmmlearn_bic(kind, data, restarts, seed)
    elif value_sets:
        out["bic_sets"] = bic_over_value_sets(kind, data, restarts, seed)
    if kind == "pomdp" and grid:
        out["fic_grid"] = fic_over_grid(kind, data, restarts, seed)
    out["seconds"] = time.perf_counter() - t0
    return out


def table(rows: list[dict], sizes: list[int], datasets: int) -> str:
    """Markdown: correct K out of `datasets` per method and cell, with the K selected."""
    extra = {"bic_sets": "BIC over value sets", "fic_grid": "FIC over the grid"}
    extra = {m: head for m, head in extra.items() if any(m in r for r in rows)}
    methods = ("fic", "bic", "hmmlearn", *extra)
    lines = ["| model | n·T | fabdsl FIC | fabdsl BIC | hmmlearn BIC | "
             + "".join(f"{head} | " for head in extra.values()) + "BIC prefers FIC's model |",
             "|---|---|---|---|---|---|" + "---|" * len(extra)]
    for kind in MODELS:
        for nT in sizes:
            cell = [r for r in rows if r["model"] == kind and r["nT"] == nT]
            if not cell:
                continue
            parts = []
            for method in methods:
                if method not in cell[0]:
                    parts.append("—")
                    continue
                ks = [r[method]["K"] for r in cell]
                wrong = sorted(k for k in ks if k != K_TRUE)
                parts.append(f"{sum(k == K_TRUE for k in ks)}/{len(ks)}"
                             + (f" (K = {', '.join(map(str, wrong))})" if wrong else ""))
            # where FIC and BIC disagree: how often BIC itself scores FIC's model higher
            # (BIC's grid fits the values 1..K only; FIC's search keeps any subset)
            split = [r for r in cell if r["fic"]["K"] != r["bic"]["K"] and "bic" in r["fic"]]
            parts.append(f"{sum(r['fic']['bic'] > r['bic']['bic'] for r in split)}/{len(split)}"
                         if split else "—")
            lines.append(f"| {kind} | {nT} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 200, 500, 1000, 2000])
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--datasets", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0,
                    help="data sets first-seed .. datasets - 1 (to finish a run in pieces)")
    ap.add_argument("--restarts", type=int, default=3)  # fd.fit's
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--value-sets", action="store_true",
                    help="POMDP: also BIC over every subset of the state values (63 fits)")
    ap.add_argument("--fic-grid", action="store_true",
                    help="POMDP: also FIC over BIC's grid (the values 1..K, K = 1..6)")
    ap.add_argument("--out", type=Path, default=None,
                    help="append every data set's record (JSON lines)")
    args = ap.parse_args(argv)
    # data set by data set over all cells, so that an interrupted run covers every cell
    cells = [(kind, nT, seed, args.restarts, args.value_sets, args.fic_grid)
             for seed in range(args.first_seed, args.datasets)
             for nT in args.sizes for kind in args.models]
    t0 = time.perf_counter()
    def report(row):  # one line per data set on stderr, as it finishes
        picks = ", ".join(f"{m} K={row[m]['K']}" for m in ("fic", "bic", "hmmlearn", "bic_sets",
                                                             "fic_grid")
                          if m in row)
        print(f"{row['model']} n·T={row['nT']} seed {row['seed']}: {picks} "
              f"({row['seconds']:.0f} s)", file=sys.stderr, flush=True)
        if args.out:  # one JSON line per data set
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")
        return row

    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            rows = [report(r) for r in pool.map(run_cell, *zip(*cells, strict=True))]
    else:
        rows = [report(run_cell(*c)) for c in cells]
    seconds = time.perf_counter() - t0
    print(table(rows, args.sizes, args.datasets))
    print(f"\n{len(cells)} data sets, {seconds:.0f} s wall on {args.jobs} process(es), "
          f"{args.restarts} restart(s) per fit, K from 1 to {K_MAX}")
    low = [(r["model"], r["nT"], r["seed"], m) for r in rows for m in ("fic", "bic")
           if r[m]["min_occupancy_over_floor"] < 1.0]
    if low:
        print(f"selected states below the support floor: {low}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

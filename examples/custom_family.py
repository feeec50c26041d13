"""A user-defined family: a Student-t policy with fixed degrees of freedom.

The model is `models/paper_synthetic.py` with the Gaussian policy replaced by a Student-t
one. Only the family's parameters and its log-density are written here; fabdsl derives
the free-parameter count (2 per state), the vectorised log-density and the M-step (numerical,
L-BFGS with the sympy gradient). Check it, or simulate and fit it::

    fabdsl check examples/custom_family.py
    python examples/custom_family.py
"""

from __future__ import annotations

import numpy as np
import sympy as sp

import fabdsl as fd


class StudentT(fd.Family):
    """Student-t density with location `loc`, scale `scale` and degrees of freedom `df`."""

    parameters = {"loc": fd.real, "scale": fd.positive, "df": fd.positive}

    def log_density(self, x: sp.Symbol, loc, scale, df) -> sp.Expr:
        """Log-density of one value `x`, as a sympy expression."""
        z = (x - loc) / scale
        return (sp.loggamma((df + 1) / 2) - sp.loggamma(df / 2)
                - sp.log(df * sp.pi) / 2 - sp.log(scale)
                - (df + 1) / 2 * sp.log(1 + z**2 / df))

    def sample(self, rng: np.random.Generator, loc: np.ndarray, scale: np.ndarray,
               df: np.ndarray) -> np.ndarray:
        """One draw per row, for `fabdsl simulate`."""
        return loc + scale * rng.standard_t(df, size=loc.shape)


model = fd.Model("student-policy", states=fd.States(max=6), discount=0.9)
s = model.state
a = model.action(fd.Real())
o = model.observation(fd.Real())
model.observe(o, fd.Normal(loc=s, scale=1))
model.act(a, StudentT(loc=fd.free(), scale=fd.free(fd.positive), df=4))
model.transition(fd.NearestRank(target=s + a))
model.reward((-s**2 - a**2 + 10) / 10)

# The parameters the data are simulated from: K = 3 states with values 1, 2, 3.
TRUTH = {
    "states": [
        {"value": 1, "policy": {"loc": 0.5, "scale": 1.0}},
        {"value": 2, "policy": {"loc": 1.5, "scale": 1.5}},
        {"value": 3, "policy": {"loc": 1.0, "scale": 0.5}},
    ],
    "transition": {"probs": [0.6, 0.3, 0.1]},
}


def main(n: int = 100, T: int = 30, seed: int = 0,
         criteria: tuple[str, ...] = ("wfic", "fic")) -> dict[str, fd.FitResult]:
    """Simulate from `TRUTH`, fit once per criterion and print what was found.

    Parameters
    ----------
    n, T
        Number of sequences and steps per sequence to simulate.
    seed
        Seed of the simulation and of the fits.
    criteria
        The criteria to fit with (``wfic``, ``fic``).

    Returns
    -------
    dict
        The `fd.FitResult` of each criterion.
    """
    compiled = fd.load_model(model)
    data = fd.simulate(compiled, TRUTH, n=n, T=T, seed=seed)
    truth = {row["value"]: row["policy"] for row in TRUTH["states"]}
    print(f"simulated {n} sequences of {T} steps from K = {len(truth)} states")
    results = {}
    for criterion in criteria:
        result = fd.fit(compiled, data, criterion=criterion, restarts=1, seed=seed)
        results[criterion] = result
        print(f"\n{criterion}: selected K = {result.n_states}, {result.seconds:.2f} s per fit")
        print(f"{'value':>6} {'loc':>7} {'true':>5} {'scale':>7} {'true':>5}")
        for row in result.parameters()["states"]:
            fitted, true = row["policy"], truth.get(row["value"], {})
            print(f"{row['value']:6g} {fitted['loc']:7.3f} {_show(true.get('loc'))}"
                  f" {fitted['scale']:7.3f} {_show(true.get('scale'))}")
    return results


def _show(value: float | None) -> str:
    return "    -" if value is None else f"{value:5.2f}"


if __name__ == "__main__":
    main()

"""A Markov-switching regression: y_t = b0_k + b1_k u_t + noise, with one noise scale
shared by every regime (Hamilton's model; `fd.shared`), so the regimes differ only in
their intercept and slope.

Per state 2 free parameters (b0, b1); the scale is 1 parameter in the global penalty
group, fitted from all states' steps together.

Simulated example (examples/switching_regression.truth.json, two regimes):

    fabdsl simulate models/switching_regression.py \\
        --params examples/switching_regression.truth.json --n 10 --T 100 --seed 0 -o sr.npz
    fabdsl fit models/switching_regression.py sr.npz --criterion fic
"""

import fabdsl as fd

model = fd.Model("switching-regression", states=fd.States(max=4))
y = model.observation(fd.Real())
u = model.input("u", fd.Real(), draw=fd.Normal(loc=0, scale=1))
b0, b1 = fd.coef("b0 b1")
model.observe(y, fd.Normal(loc=b0 + b1 * u, scale=fd.shared(fd.positive)))
model.transition(fd.Tabular())

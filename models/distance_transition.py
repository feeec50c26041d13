"""A user-declared transition by its log-probability (`fd.LogScore`): the chain jumps
to states whose value is near the previous value plus the action, with a sharpness
`lam` that the fit estimates,

    p(s_t = j | s_{t-1} = i, a_{t-1}) ∝ exp(-lam (v_j - v_i - a_{t-1})^2),

a smooth relative of the paper's nearest-rank transition. `lam` is one global
coefficient (penalised with the number of transitions).

Simulated example (examples/distance_transition.truth.json, three states):

    fabdsl simulate models/distance_transition.py \\
        --params examples/distance_transition.truth.json --n 30 --T 40 --seed 0 -o dt.npz
    fabdsl fit models/distance_transition.py dt.npz --criterion fic
"""

import fabdsl as fd

model = fd.Model("distance-transition", states=fd.States(max=4))
a = model.action(fd.Real())
o = model.observation(fd.Real())
model.observe(o, fd.Normal(loc=model.state, scale=0.5))
model.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
lam = fd.coef("lam")
model.transition(fd.LogScore(-lam * (fd.s_next - fd.s_prev - a) ** 2))

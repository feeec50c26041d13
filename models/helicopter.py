"""The helicopter-control POMDP of the paper's section 5.3 (spec §6).

Observations are the norms of the three angle readings, actions the norms of the four
stick inputs (see `fabdsl.io.helicopter.from_flights`). The observation density is the
paper's 0.5 exp(-0.5 |o - s|), a Laplace density of scale 2 (the paper drops the absolute
value). The paper does not state the transition family for this data; we use the
nearest-rank family of its synthetic experiments. The paper selected K = 4.
"""

import fabdsl as fd

model = fd.Model("helicopter", states=fd.States(max=8), discount=0.9)
s = model.state
a = model.action(fd.Real())
o = model.observation(fd.Real())
model.observe(o, fd.Laplace(loc=s, scale=2))
model.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
model.transition(fd.NearestRank(target=s + a))
model.reward(-s**2 - a**2 + 10)

"""The synthetic POMDP of the paper's sections 5.1-5.2 (spec §6).

States 1..K with values v_k = k, observation N(o; s, 1), a Gaussian policy per state,
nearest-rank transitions on s + a, reward (-s^2 - a^2 + 10) / 10. The paper states neither
the transition vector nor the discount: we use lambda = (0.6, 0.3, 0.1) (in
`examples/paper_synthetic.truth.json`) and beta = 0.9.
"""

import fabdsl as fd

model = fd.Model("paper-synthetic", states=fd.States(max=8), discount=0.9)
s = model.state
a = model.action(fd.Real())
o = model.observation(fd.Real())
model.observe(o, fd.Normal(loc=s, scale=1))
model.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
model.transition(fd.NearestRank(target=s + a))
model.reward((-s**2 - a**2 + 10) / 10)

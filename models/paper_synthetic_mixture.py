"""The paper's synthetic POMDP with a mixture policy: at most J = 5 Gaussian components per
state (section 5.1 and Table 3), so FABPS chooses each state's policy complexity.

Everything else is `paper_synthetic.py`: values 1..K, N(o; s, 1), nearest-rank
transitions on s + a, reward (-s^2 - a^2 + 10) / 10, beta = 0.9.
"""

import fabdsl as fd

model = fd.Model("paper-synthetic-mixture", states=fd.States(max=8), discount=0.9)
s = model.state
a = model.action(fd.Real())
o = model.observation(fd.Real())
model.observe(o, fd.Normal(loc=s, scale=1))
component = fd.Normal(loc=fd.free(), scale=fd.free(fd.positive))
model.act(a, fd.Mixture(component, max_components=5))
model.transition(fd.NearestRank(target=s + a))
model.reward((-s**2 - a**2 + 10) / 10)

"""Test fixture: raw reward-to-go weights with a reward that is always negative."""

import fabdsl as fd

model = fd.Model("raw-negative", states=fd.States(max=3), weights=fd.Weights(transform="raw"))
s = model.state
a = model.action(fd.Real())
o = model.observation(fd.Real())
model.observe(o, fd.Normal(loc=s, scale=1))
model.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
model.transition(fd.NearestRank(target=s + a))
model.reward(-s**2 - a**2 - 1)

"""Test fixture: a linear-Gaussian policy on two features with l0 selection per state (as
`tests/test_linear_policy.py`'s `linear_model`), as a model file a Dask worker can load."""

import fabdsl as fd

model = fd.Model("linear", states=fd.States(max=4), discount=0.9)
s = model.state
a = model.action(fd.Real())
o = model.observation(fd.Real())
f = model.features(fd.Real(2))
model.observe(o, fd.Normal(loc=s, scale=1))
model.act(a, fd.LinearGaussian(features=[f[0], f[1], f[0] * f[1]]))
model.transition(fd.Tabular())
model.reward(-(a**2) / 10)

"""Test fixture: discrete actions Discrete(3), a Categorical policy, tabular transitions."""

import fabdsl as fd

model = fd.Model("discrete-actions", states=fd.States(max=3))
a = model.action(fd.Discrete(3))
o = model.observation(fd.Real())
model.observe(o, fd.Normal(loc=fd.free(), scale=1))
model.act(a, fd.Categorical())
model.transition(fd.Tabular())

"""Rows the old latency bench did not have, measured the same way on any checkout (run it with that checkout's
python, from outside the checkout): one whole 300-point enhanced Log-GP run on the single_branch scenario,
seed 0 (thread CPU per suggestion, the refits, a digest of the 300 picks so two checkouts can be compared for
identical behaviour) and the cold start with the hyperparameters fitted on all N points at N = 100/300/1000
(thread CPU, the fitted hyperparameters and the growth exponents).  Usage: python latency-ab-extra.py LABEL"""
import hashlib
import sys
import time

import numpy as np

from tasai.bench.blind import Protocol, make_world
from tasai.bench.latency_discovery import _ctx, _problem
from tasai.plugins import default_registry

try:                                        # the layer folders (tasai.planning, tasai.run) ...
    from tasai.planning.gp import LogGP
    from tasai.planning.policy import Dataset
    from tasai.run.streams import RunStreams
except ImportError:                         # ... or a checkout from before them
    from tasai.gp import LogGP
    from tasai.policy import Dataset
    from tasai.streams import RunStreams

label = sys.argv[1] if len(sys.argv) > 1 else "?"
world = make_world("single_branch", Protocol())
streams = RunStreams(0)
rng, noise = streams.planner_rng(), streams.rng("noise")
data = Dataset.empty()
pol = default_registry().create("discovery", "enhanced_loggp")
picks, cpu = [], []
while len(data) < 300:
    c0 = time.thread_time()
    p = pol.suggest(_ctx(world, data, rng), 1)[0]
    cpu.append(time.thread_time() - c0)
    picks.append((p.H, p.E))
    I, s = world.measure(p.H, p.E, noise)
    data.append(p.H, p.hkl, p.E, I, s, 60.0, p.phase)
digest = hashlib.sha256(np.asarray(picks, float).tobytes()).hexdigest()[:16]
print(f"{label}: 300-point run: mean thread CPU per suggestion {np.mean(cpu) * 1e3:.2f} ms, "
      f"{pol.gp.n_refits} refits, picks sha256 {digest}")
world, data, _, _ = _problem(1000)
c = world.candidates
out = []
for n in (100, 300, 1000):
    H, E, I, S = data.H[:n], data.E[:n], data.I[:n], data.sigma[:n]
    gp = LogGP(world.cut.h_range, world.cut.e_range, fit_max=n)
    c0 = time.thread_time()
    gp._fit(H, E, I, S)
    fit = time.thread_time() - c0
    gp._build(H, E, I, S)
    gp.attach(c.H, c.E)
    tot = time.thread_time() - c0
    out.append((n, fit * 1e3, tot * 1e3))
    print(f"{label}: fit on all N = {n}: fit CPU {fit * 1e3:.0f} ms, cold start CPU {tot * 1e3:.0f} ms, "
          f"(s2, l_H, l_E, tau2) = {np.array2string(np.array([gp.hyper.s2, *gp.hyper.l, gp.hyper.tau2]), precision=8)}")
ns = np.log([o[0] for o in out])
print(f"{label}: growth exponent (log-log slope over N = 100/300/1000): fit "
      f"{np.polyfit(ns, np.log([o[1] for o in out]), 1)[0]:.2f}, cold start "
      f"{np.polyfit(ns, np.log([o[2] for o in out]), 1)[0]:.2f}")

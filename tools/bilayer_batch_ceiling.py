"""Diagnostic (uses the truth; never part of a planner): how often can *any* first batch after the bilayer
seeds be decisive?  (``tasai bench bilayer``, examples/bilayer.toml, batch 5, ratio 100, P(M_A) = 0.992.)

Both candidates have one nonlinear free parameter (J_par) and a linear one (the amplitude), so their global
refit to any set of points is exact on a J_par grid with the amplitude in closed form.  With that exact refit:

* ``greedy5``: the five points chosen one by one, each maximising the monolayer's refitted chi2 given the
  points before it, with the truth's noise-free intensities (the best a planner that knew the truth could
  do greedily with all five points of the batch injected);
* ``pair+fill``: the protocol's action space - two injected probes plus three refinement points; the fill is
  the monolayer's D-optimal (J_par, amplitude) triple after the seeds (the zone-boundary flanks, where the
  run's physics mode measures), the pair the best of all pairs among the 250 best single probes given it;

each design is then measured ``--draws`` times with the benchmark's Gaussian noise (seeds included), both
models refitted exactly, and the fraction with ln(ratio) >= ln 100 + ln(0.992/0.008) is printed.

    OPENBLAS_NUM_THREADS=1 python tools/bilayer_batch_ceiling.py [--draws 400]
"""
from __future__ import annotations

import argparse
import json
import math

import numpy as np

from tasai.bench.ghost_optic import load_example
from tasai.config import load_config
from tasai.inference import build_candidates
from tasai.noise import predict_sigma
from tasai.window import Cut, grid_candidates, make_candidates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=400)
    args = ap.parse_args()
    cfg, _ = load_config(data=load_example("bilayer", None), overrides=[])
    models = {m.name: m for m in build_candidates(cfg)}
    A, B = models["M_A"], models["M_B"]
    obs_t = cfg.observation_for(cfg.instrument.truth.observation)   # [observation] with the truth's overrides
    truth = {**cfg.instrument.truth.params, "amplitude": obs_t.amplitude}
    bkg = obs_t.background
    cut = Cut.from_config(cfg.window)
    cand = grid_candidates(cut, cfg.window.n_h, cfg.window.n_e, None)
    seeds = make_candidates(cut, np.array([s[0] for s in cfg.seeds]), np.array([s[1] for s in cfg.seeds]), None)

    def I(m, J, amp, c):
        return np.asarray(m.obs.intensity({**m.fixed, "J_par": J, "amplitude": amp}, c.hkl, c.E, c.sigma_e), float)

    def sig(x):
        return np.asarray(predict_sigma(np.maximum(x, 0), cfg.run.count_time, cfg.instrument.noise), float)

    yC, yS = I(B, truth["J_par"], truth["amplitude"], cand) - bkg, I(B, truth["J_par"], truth["amplitude"], seeds) - bkg
    wC, wS = 1 / sig(yC + bkg) ** 2, 1 / sig(yS + bkg) ** 2
    Js = np.linspace(truth["J_par"] - 0.3, truth["J_par"] + 0.3, 601)
    shape = {n: (np.stack([I(m, J, 1.0, cand) - bkg for J in Js], 1), np.stack([I(m, J, 1.0, seeds) - bkg for J in Js], 1))
             for n, m in (("A", A), ("B", B))}
    fC, fS = shape["A"]

    def sums(idx):
        idx = list(idx)
        return ((wS[:, None] * fS ** 2).sum(0) + (wC[idx, None] * fC[idx] ** 2).sum(0),
                (wS[:, None] * fS * yS[:, None]).sum(0) + (wC[idx, None] * fC[idx] * yC[idx, None]).sum(0),
                float((wS * yS ** 2).sum() + (wC[idx] * yC[idx] ** 2).sum()))

    def add_one(s, idx=slice(None)):   # the monolayer's exact refitted chi2 with each candidate idx added
        ff, fy, yy = s
        f, w, y = fC[idx], wC[idx], yC[idx]
        nff, nfy, nyy = ff[None] + w[:, None] * f ** 2, fy[None] + w[:, None] * f * y[:, None], yy + w * y ** 2
        return (nyy[:, None] - nfy ** 2 / nff).min(1)

    greedy: list[int] = []
    for _ in range(cfg.run.batch_size):
        T = add_one(sums(greedy))
        T[greedy] = -1
        greedy.append(int(np.argmax(T)))

    # D-optimal refinement triple for the monolayer at the truth's shared parameters, after the seeds
    th = np.array([truth["J_par"], truth["amplitude"]])

    def jac(c):
        out = []
        for q in range(2):
            h = 1e-4 * max(1.0, abs(th[q]))
            p, m_ = th.copy(), th.copy()
            p[q] += h
            m_[q] -= h
            out.append((I(A, *p, c) - I(A, *m_, c)) / (2 * h))
        return np.stack(out, 1)
    gC, gS = jac(cand), jac(seeds)
    F = (gS * wS[:, None]).T @ gS
    fill: list[int] = []
    for _ in range(cfg.run.batch_size - cfg.audit.max_inject):
        gain = np.log1p(wC * np.einsum("ni,ij,nj->n", gC, np.linalg.inv(F + 1e-12 * np.eye(2)), gC))
        gain[fill] = -1
        j = int(np.argmax(gain))
        fill.append(j)
        F += wC[j] * np.outer(gC[j], gC[j])
    base = sums(fill)
    T1 = add_one(base)
    top = np.argsort(-T1)[:250]
    best = (-1.0, (0, 0))
    for a, i in enumerate(top[:-1]):
        s = sums(fill + [int(i)])
        T = add_one(s, top[a + 1:])
        k = int(np.argmax(T))
        if T[k] > best[0]:
            best = (float(T[k]), (int(i), int(top[a + 1 + k])))
    pair = list(best[1])

    fBC, fBS = shape["B"]
    need = math.log(cfg.stop.decisive_ratio) + math.log(A.prior / B.prior)
    rng = np.random.default_rng(1)

    def evaluate(S):
        S = np.asarray(S)
        y0 = np.concatenate([yS, yC[S]])
        sd = np.concatenate([1 / np.sqrt(wS), 1 / np.sqrt(wC[S])])
        w = 1 / sd ** 2
        fa, fb = np.vstack([fS, fC[S]]), np.vstack([fBS, fBC[S]])
        llr = np.empty(args.draws)
        for d in range(args.draws):
            y = y0 + rng.normal(0, sd)

            def chi(f):
                ff, fy = (w[:, None] * f ** 2).sum(0), (w[:, None] * f * y[:, None]).sum(0)
                return float(((w * y ** 2).sum() - fy ** 2 / ff).min())
            llr[d] = 0.5 * (chi(fa) - chi(fb))
        return float(np.mean(llr)), float(np.mean(llr >= need))

    # cross-check of the exact profile refit against the run's inference engine (multi-start lmfit fits)
    from tasai.inference import InferenceEngine
    from tasai.policy import Dataset
    data = Dataset.empty()
    pts = [(seeds, i) for i in range(len(seeds.E))] + [(cand, j) for j in greedy]
    for c, i in pts:
        yy = (yS[i] if c is seeds else yC[i]) + bkg
        data.append(c.H[i], c.hkl[i], c.E[i], yy, 1 / math.sqrt(wS[i] if c is seeds else wC[i]), 60.0, "x")
    engine = InferenceEngine([A, B], cfg.inference.model_copy(update={"mcmc": False}), np.random.default_rng(0))
    st = engine.update(data, np.zeros(len(data)))
    ff, fy, yy = sums(greedy)
    profile = float((yy - fy ** 2 / ff).min())
    result = {"need": need, "profile_chi2": profile, "engine_chi2": float(st.fits["M_A"].chi2)}

    fmt = lambda S: ", ".join(f"({cand.H[j]:.3f}, {cand.E[j]:.2f})" for j in S)
    print(f"decisive after the first batch needs ln(ratio) >= {need:.2f} nats; {args.draws} noise draws per design")
    print(f"  check: monolayer chi2 of the greedy5 design, exact profile {profile:.3f}, inference engine "
          f"{result['engine_chi2']:.3f}")
    for key, label, S in (("greedy5", "greedy5 (all five injected)", greedy),
                          ("pair_fill", "pair + refinement fill", pair + fill)):
        mean, p = evaluate(S)
        result[key] = {"mean_ln_ratio": mean, "p_decisive": p}
        print(f"  {label:28s} {fmt(S)}\n  {'':28s} mean ln ratio {mean:.2f}, P(decisive at the first batch) = {p:.3f}")
    print("JSON " + json.dumps(result))


if __name__ == "__main__":
    main()

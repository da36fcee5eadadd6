"""A dispersion table from real data: the magnon energies of MnTe along (1+x, 0, 1+x) at 5 K, from the
constant-Q energy scans of HFIR HB-3 experiment 813 (../shared/data/mnte-hb3-exp813, the public test data
of the neutrons/TAVI repository).

    python examples/magnet/hb3_dispersion.py [DATA_DIR] [OUT.csv]

For every Q = (1+x, 0, 1+x) with x > 0 the energy scans at that Q (read with tasai's SPICE reader) are
merged, normalised to the scans' monitor channel (counts per 60 mcu, the preset), and one Gaussian on a
linear background is fitted by weighted least squares (Poisson errors) in a window of +-5 meV around the
strongest point above 3 meV (the elastic line and the zone-centre region are left out).  The table gets the
Gaussian's centre and its standard error (scaled by sqrt(reduced chi2) when that exceeds 1, with
:data:`SYSTEMATIC` in quadrature) as E and sigma_E; a fit whose centre leaves the window, whose error exceeds 2 meV or whose Gaussian sigma is outside
0.6-4 meV (narrower than HB-3's energy resolution: a spurion, such as the one near 44.4 meV the experimenters
checked) is dropped and said so.  Scans whose Q agree to 1e-3 r.l.u. are merged.  The
energies are the peak positions of the measured line shape: the resolution's focusing shifts them by a
fraction of the width, which the dispersion fit does not model (the intensity fit does).
"""
from __future__ import annotations

import os
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.optimize import curve_fit

from tasai.api import read_scan

ROOT = Path(__file__).resolve().parents[2]
# $TASAI_SHARED_DATA, else the first shared/data beside the checkout or one of its parents (a worktree)
_base = os.environ.get("TASAI_SHARED_DATA") or next(
    (str(b / "shared" / "data") for b in ROOT.parents if (b / "shared" / "data").is_dir()), "../shared/data")
DATA = Path(_base) / "mnte-hb3-exp813" / "Datafiles"


#: meV added in quadrature to each centre's statistical error: the peak of a resolution-convolved line is not
#: the dispersion's energy (focusing shifts it by a fraction of the ~1-2 meV width, most where the branch is
#: steep); a dispersion fit does not model that, so it is an error of the table, not a fitted quantity
SYSTEMATIC = 0.5


def gauss_lin(E, a, e0, s, b0, b1):
    return a * np.exp(-0.5 * ((E - e0) / s) ** 2) + b0 + b1 * (E - e0)


def main(data: Path = DATA, out: Path = ROOT / "examples" / "magnet" / "mnte_hb3_dispersion.csv") -> int:
    by_q = defaultdict(list)
    for f in sorted(data.glob("HB3_exp0813_scan*.dat")):
        s = read_scan(f)
        d = s.data
        if "e" not in d or len(d["e"]) < 10:
            continue
        h, k, l, e = (np.asarray(d[x], float) for x in ("h", "k", "l", "e"))
        T = np.asarray(d.get("temp", [np.nan]), float)
        if np.ptp(h) > 1e-3 or np.ptp(l) > 1e-3 or np.ptp(e) < 3 or abs(np.nanmean(T) - 5) > 1:
            continue        # constant-Q energy scans at 5 K only
        x = h[0] - 1
        if abs(k[0]) > 1e-3 or abs(l[0] - 1 - x) > 2e-3 or not 0.01 < x <= 0.5 + 1e-6:
            continue        # on (1+x, 0, 1+x)
        mon = np.asarray(d[s.norm.channel] if s.norm is not None and s.norm.channel in d else d["monitor"], float)
        keep = mon > 0
        by_q[round(float(x), 3)].append((f.name, e[keep], np.asarray(d["detector"], float)[keep], mon[keep]))
    rows, dropped = [], []
    for x in sorted(by_q):
        E = np.concatenate([t[1] for t in by_q[x]])
        c = np.concatenate([t[2] for t in by_q[x]])
        m = np.concatenate([t[3] for t in by_q[x]])
        y = c / m * 60.0
        sy = np.sqrt(np.maximum(c, 1.0)) / m * 60.0
        o = np.argsort(E)
        E, y, sy = E[o], y[o], sy[o]
        ok = E > 3.0
        if ok.sum() < 8:
            continue
        i0 = np.flatnonzero(ok)[np.argmax(np.convolve(y[ok], np.ones(3) / 3, mode="same"))]
        w = (np.abs(E - E[i0]) < 5.0) & ok
        try:
            p, cov = curve_fit(gauss_lin, E[w], y[w], p0=[y[i0] - np.median(y[w]), E[i0], 1.5, np.median(y[w]), 0.0],
                               sigma=sy[w], absolute_sigma=True, maxfev=20000)
        except RuntimeError:
            dropped.append((x, "no convergence"))
            continue
        r = (y[w] - gauss_lin(E[w], *p)) / sy[w]
        red = float(r @ r) / max(w.sum() - 5, 1)
        stat = float(np.sqrt(cov[1, 1]) * np.sqrt(max(red, 1.0)))
        se = float(np.hypot(stat, SYSTEMATIC))
        if not (E[w].min() < p[1] < E[w].max()) or stat > 2.0 or p[0] <= 0:
            dropped.append((x, f"centre {p[1]:.2f} +- {stat:.2f} meV"))
            continue
        if not 0.6 <= abs(p[2]) <= 4.0:
            dropped.append((x, f"peak at {p[1]:.2f} meV with width {abs(p[2]):.2f} meV: narrower than the resolution "
                               f"(a spurion) or broader than a magnon line"))
            continue
        rows.append((1 + x, 0.0, 1 + x, float(p[1]), se, abs(float(p[2])), float(p[0]),
                     "+".join(t[0][-8:-4] for t in by_q[x])))
    with open(out, "w") as fh:
        fh.write("# MnTe magnon energies along (1+x, 0, 1+x) at 5 K: peak centres of one Gaussian + linear background\n"
                 "# fitted to the constant-Q energy scans of HFIR HB-3 experiment 813 (IPTS-34735, public test data of\n"
                 "# the neutrons/TAVI repository; ../shared/data/mnte-hb3-exp813), by examples/magnet/hb3_dispersion.py.\n"
                 f"# sigma_E = the centre's standard error (x sqrt(reduced chi2) when > 1) and {SYSTEMATIC} meV in quadrature\n"
                 "# (the resolution's shift of a peak centre); width = the Gaussian sigma (meV,\n"
                 "# resolution included); intensity = its amplitude (counts per 60 mcu); scans = the SPICE scan numbers merged.\n")
        fh.write("h,k,l,E,sigma_E,width,intensity,scans\n")
        for r in rows:
            fh.write(f"{r[0]:.4f},{r[1]:.1f},{r[2]:.4f},{r[3]:.3f},{r[4]:.3f},{r[5]:.3f},{r[6]:.4g},{r[7]}\n")
    print(f"{out}: {len(rows)} energies" + (f"; dropped {dropped}" if dropped else ""))
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    sys.exit(main(*(Path(a) for a in args)))

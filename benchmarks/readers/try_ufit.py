"""Try ufit's own loader on the facility files (docs/data_readers.md): run with the python of a venv that has ufit
installed (never tasai's), e.g. `python -m venv /tmp/v && /tmp/v/bin/pip install ufit && /tmp/v/bin/python try_ufit.py FILE...`."""
import sys, time
t0 = time.time()
from ufit.data.loader import Loader
print(f"import ufit.data: {time.time()-t0:.2f} s")
for f in sys.argv[1:]:
    t = time.time()
    L = Loader()
    L.template = f
    try:
        d = L._inner_load(0, "auto", "auto", None, "auto", 1)
        m = d.meta
        lat = {k: m[k] for k in m if k.lower() in ("as", "bs", "cs", "aa", "bb", "cc", "latticeconstants",
                                                    "sample_lattice", "lattice")}
        hkle = m.get("hkle")
        print(f"OK  {f.split('/')[-1]}: {len(d.x)} points; x={d.xcol} y={d.ycol} norm={d.ncol} "
              f"first (x, counts, norm) = ({d.x[0]:g}, {d.y_raw[0]:g}, {d.norm_raw[0]:g}); "
              f"hkle={'yes' if hkle is not None else 'no'}; lattice keys={list(lat)} [{time.time()-t:.3f} s]")
    except Exception as exc:
        print(f"ERR {f.split('/')[-1]}: {type(exc).__name__}: {str(exc)[:160]} [{time.time()-t:.3f} s]")

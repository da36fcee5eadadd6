"""Try neutron-tavi's own loader on the facility files (docs/data_readers.md): run with the python of a venv that has neutron-tavi
installed (never tasai's), e.g. `python -m venv /tmp/v && /tmp/v/bin/pip install neutron-tavi && /tmp/v/bin/python try_tavi.py FILE...`."""
import glob, sys, time, json
t0 = time.time()
from tavi.data.spice_reader import read_spice_datafile
print(f"import tavi.data.spice_reader: {time.time()-t0:.2f} s")
F = "/work/shared/data/formats"
for f in [f"{F}/HB1A_exp0718_scan0222.dat", f"{F}/scan0001.dat", f"{F}/scan0005", f"{F}/scan0004.bt7",
          f"{F}/scan0003.ng5", f"{F}/not-tas-grasp-sans.dat", "/work/wt/readers/tests/data/formats/nicos_escan_time.dat"]:
    t = time.time()
    try:
        meta, data, other, err = read_spice_datafile(f)
        n = len(next(iter(data.values()))) if data else 0
        print(f"OK  {f.split('/')[-1]}: {n} rows, {len(data or {})} columns; lattice={meta.get('latticeconstants')!r}; "
              f"preset={meta.get('preset_channel')!r}/{meta.get('preset_value')!r}; first h,k,l,e,detector="
              f"{[float(data[c][0]) for c in ('h','k','l','e','detector') if data and c in data]} [{time.time()-t:.3f} s]")
    except Exception as exc:
        print(f"ERR {f.split('/')[-1]}: {type(exc).__name__}: {str(exc)[:150]} [{time.time()-t:.3f} s]")
t = time.time(); ok = bad = 0; rows = 0; errs = []
for f in sorted(glob.glob("/work/shared/data/mnte-hb3-exp813/Datafiles/*.dat")):
    try:
        meta, data, other, err = read_spice_datafile(f)
        ok += 1; rows += len(next(iter(data.values())))
    except Exception as exc:
        bad += 1; errs.append(f"{f.split('/')[-1]}: {exc}")
print(f"HB-3 folder: {ok} read, {bad} failed, {rows} rows, {time.time()-t:.2f} s; {errs[:3]}")
t = time.time()
try:
    from tavi.data.scan import Scan
    s = Scan.from_spice("/work/shared/data/mnte-hb3-exp813", 50)
    print(f"Scan.from_spice(exp813, 50): {s!r}"[:300], f"[{time.time()-t:.2f} s]")
    print("scan_info:", str(s.scan_info)[:300])
except Exception as exc:
    print(f"Scan.from_spice: {type(exc).__name__}: {str(exc)[:200]} [{time.time()-t:.2f} s]")

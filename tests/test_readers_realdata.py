"""The real HFIR HB-3 MnTe experiment (../shared/data/mnte-hb3-exp813, 97 SPICE files): every file reads or
is refused with a reason, points checked by hand against the raw text, and ``tasai data`` on the whole
folder.  Marker ``realdata`` (its own CI step; the data stay in ../shared)."""
from __future__ import annotations

import subprocess
import sys

import pytest

from shared_data import require
from tasai.data.readers import common_normalisation, read_paths, read_scan, scan_points

pytestmark = pytest.mark.realdata


def exp813(*parts):
    return require("mnte-hb3-exp813", *parts)


def test_hb3_scan50_three_points_by_hand():
    s = read_scan(exp813("Datafiles", "HB3_exp0813_scan0050.dat"))
    pts = {p["source"]["line"]: p for p in scan_points(s)}
    # line 31: "1  1.3000  0.0000  1.3000  24.7498  14.7000  39.061  8.000  150721.000  60.000 ..."
    p = pts[31]
    assert (p["h"], p["k"], p["l"], p["E"], p["counts"], p["count_time"], p["monitor"]) == \
        (1.3, 0.0, 1.3, 24.7498, 8.0, 39.061, 60.0)
    assert p["source"]["temperature"] == 4.9992       # column vti; 'temp' is the 5 K set point
    # line 45: "15  1.3000  0.0000  1.3000  21.2502  14.7000  42.990  3.000  150721.000  60.000"
    assert (pts[45]["E"], pts[45]["counts"], pts[45]["count_time"]) == (21.2502, 3.0, 42.990)
    # line 59: "29  1.3000  0.0000  1.3000  17.7502  14.7000  46.179  4.000  150721.000  60.000"
    assert (pts[59]["E"], pts[59]["counts"], pts[59]["source"]["point"]) == (17.7502, 4.0, 29)
    assert s.instrument["fixed"] == "Ef" and s.instrument["fixed_energy"] == 14.7      # "... ef 14.7 preset mcu 60"
    assert s.lattice["gamma"] == 120.0 and s.lattice["a"] == 4.128474
    assert s.norm.unit == "counts / 60 mcu" and s.instrument["senses"] == [-1, 1, -1]


def test_whole_hb3_folder_reads_or_refuses_with_reasons():
    scans, refused = read_paths([exp813()])
    assert len(scans) == 97 and all(s.format == "spice" for s in scans)
    # the non-data files beside them (README, log, UB configurations, expconf.ini) are refused with a reason
    assert len(refused) == 11 and all("not a triple-axis format" in r.reason for r in refused)
    tas = [s for s in scans if s.is_tas]
    align = [s for s in scans if not s.is_tas]
    assert len(tas) + len(align) == 97 and len(tas) >= 50
    assert all("alignment" in s.reason for s in align)
    # mcu 60 and mcu 120 scans are fitted together on one scale: counts / 60 mcu
    n = common_normalisation(tas)
    assert n.unit == "counts / 60 mcu"
    s120 = next(s for s in tas if s.norm.preset == 120.0)
    p = scan_points(s120, n)[0]
    assert p["intensity"] == pytest.approx(p["counts"] / 2) and p["source"]["norm"]["exposure"] == 2.0


def test_tasai_data_on_the_hb3_folder():
    r = subprocess.run([sys.executable, "-m", "tasai", "data", str(exp813("Datafiles"))], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    last = [ln for ln in r.stdout.splitlines() if ln.startswith("97 files: 97 read")]
    assert last, r.stdout[-2000:]
    assert "fitted together: intensities in counts / 60 mcu" in r.stdout


def test_load_data_on_the_hb3_folder_keeps_every_counted_point():
    from tasai.data.datafile import load_data
    ps = load_data([exp813("Datafiles")])
    # 56 triple-axis scans, 2995 rows, of which 10 a stopped scan never counted (detector 0 with time or
    # monitor 0: scans 33, 34, 38, 40, 41, 68, 70, 76, 78, 82, 96, 97 minus the alignment ones)
    assert ps.unit == "counts / 60 mcu" and len(ps.files) == 56 and len(ps) == 2985
    assert any("skipped 41 alignment scans" in n for n in ps.notes)
    s34 = next(s for s in ps.scans if s.path.endswith("scan0034.dat"))
    assert any("never counted" in n and "line 41" in n for n in s34.notes)
    assert all(p["source"]["norm"]["value"] > 0 and p["count_time"] > 0 for p in ps.points)
    # every point's (h, k, l, E) is the file's own: (1.3, 0, 1.3) at 24.7498 meV is scan 50's first point
    [p] = [p for p in ps.points if p["source"]["scan"] == 50 and p["source"]["line"] == 31]
    assert (p["h"], p["k"], p["l"], p["E"], p["counts"]) == (1.3, 0.0, 1.3, 24.7498, 8.0)

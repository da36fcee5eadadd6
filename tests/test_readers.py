"""Facility file readers (tasai.data.readers and the built-in ``reader`` plugins): each format's points are
checked against the raw text by hand (the numbers in the asserts are read off the file, the comment
cites the line), the per-file metadata, the normalisation, sniffing by content, and bad files giving one
line with the file, the line and what was expected.

The files in tests/data/formats/ come from neutronpy's test suite (MIT; see its README there)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tasai.data.readers import DataFileError, common_normalisation, read_paths, read_scan, scan_points
from tasai.errors import UsageError

DATA = Path(__file__).parent / "data" / "formats"
HB1A = DATA / "HB1A_exp0718_scan0222.dat"


def tasai(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "tasai", *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def by_line(points, line):
    [p] = [p for p in points if p["source"]["line"] == line]
    return p


# ---------------------------------------------------------------------------------------------- SPICE


def test_spice_hb1a_three_points_by_hand():
    s = read_scan(HB1A)
    assert s.format == "spice" and s.kind == "tas" and len(s) == 196
    pts = scan_points(s)
    # line 31: "1  -0.0002  1.0001  -0.0400  10.263  168.000 259617.000  10.000 ... 0.0007  1.5157  1.6090  1.0000"
    p = by_line(pts, 31)
    assert (p["h"], p["k"], p["l"], p["E"]) == (-0.0002, 1.0001, -0.0400, 0.0007)
    assert p["counts"] == 168 and p["count_time"] == 10.263 and p["monitor"] == 10.0
    assert p["source"]["temperature"] == 1.6090 and p["source"]["point"] == 1
    # line 130: "100  -0.0011  1.0001  0.1580  10.271  249.000 259617.000  10.000 ... -0.0000  1.5063  1.6014"
    p = by_line(pts, 130)
    assert (p["h"], p["k"], p["l"], p["E"]) == (-0.0011, 1.0001, 0.1580, -0.0)
    assert p["counts"] == 249 and p["count_time"] == 10.271 and p["source"]["temperature"] == 1.6014
    # line 226 (the last): "196  -0.0007  0.9999  0.3500  10.316  222.000 259617.000  10.000"
    p = by_line(pts, 226)
    assert (p["h"], p["k"], p["l"]) == (-0.0007, 0.9999, 0.3500) and p["counts"] == 222
    # preset mcu 10 (header lines 24-26), every point counted to mcu = 10: intensity = counts per 10 mcu
    assert s.norm.mode == "monitor" and s.norm.channel == "mcu" and s.norm.preset == 10.0
    assert p["intensity"] == 222.0 and p["sigma"] == pytest.approx(np.sqrt(222.0))
    assert p["source"]["norm"]["unit"] == "counts / 10 mcu"


def test_spice_hb1a_header():
    s = read_scan(HB1A)
    # line 19: "# latticeconstants = 13.659912,9.922999,6.896657,90.000000,90.000000,90.000000"
    assert s.lattice == {"a": 13.659912, "b": 9.922999, "c": 6.896657, "alpha": 90.0, "beta": 90.0, "gamma": 90.0}
    # line 20: "# ubmatrix = -0.002420,0.072257,0.100960,-0.003695,0.069997,-0.104056,-0.073074,-0.005932,0.001919"
    assert s.ub[0] == [-0.002420, 0.072257, 0.100960] and s.ub[2][2] == 0.001919
    i = s.instrument
    assert i["name"] == "HB1A" and i["mono"] == "PG002" and i["mono_d"] == 3.355 and i["ana_d"] == 3.355
    assert i["collimation"] == [40, 40, 40, 60]          # line 15: "# collimation = 40-40-40-60"
    assert i["senses"] == [1, -1, 1]                      # line 14: "# sense = +-+"
    assert i["mosaic"] == {"sample": 30.0}                # line 18
    # elastic: ei and ef columns both 14.6339 (the fixed side is not in a SPICE header)
    assert i["fixed"] is None and i["fixed_energy"] == pytest.approx(14.6339)
    p = s.provenance
    assert p["scan"] == 222 and p["command"] == "scan h 0 k 1 l -0.04 0.35 0.002 preset mcu 10"
    assert p["date"] == "3/12/2016" and p["completed"] is True
    assert s.roles["temperature"] == "tsample"
    # SPICE's m1 m2 s1 s2 a1 a2 become tasai's a1..a6: s2 (sample 2theta) is a4; line 31: s2 = -13.7081
    assert s.angles["a4"] == "s2" and scan_points(s)[0]["angles"]["a4"] == -13.7081


def test_spice_countfile_preset_is_inferred_from_the_constant_monitor():
    s = read_scan(DATA / "scan0001.dat")
    # "# preset_type = countfile" names no channel; mcu = 600.000 on every row (line 30: "... 1295401.000  600.000")
    assert s.norm.channel == "mcu" and s.norm.preset == 600.0 and "countfile" in s.norm.origin
    pts = scan_points(s)
    # line 30: "1  0.5998  0.0002  0.0000  3.9954  583.735  93.000  1295401.000  600.000"
    p = by_line(pts, 30)
    assert (p["h"], p["k"], p["l"], p["E"], p["counts"], p["count_time"]) == (0.5998, 0.0002, 0.0, 3.9954, 93.0, 583.735)
    # line 70 (the last, Pt. 41): "41  1.4001  0.0003  0.0000  3.9954  583.096  59.000"
    p = by_line(pts, 70)
    assert (p["h"], p["counts"], p["count_time"], p["source"]["point"]) == (1.4001, 59.0, 583.096, 41)
    assert s.lattice["c"] == 6.25 and s.instrument["collimation"] == [48, 80, 80, 240]


def test_spice_monitor_normalisation_uses_the_preset_channel(tmp_path):
    """Two points, one counted to twice the monitor: the intensities are counts per preset, not per second."""
    text = HB1A.read_text().splitlines()
    rows = [i for i, ln in enumerate(text) if ln.strip() and not ln.startswith("#")]
    keep = text[:rows[0]] + [text[rows[0]], text[rows[1]].replace("    10.000 ", "    20.000 ", 1)] + text[rows[-1] + 1:]
    f = tmp_path / "two.dat"
    f.write_text("\n".join(keep) + "\n")
    s = read_scan(f)
    p = scan_points(s)
    assert [q["monitor"] for q in p] == [10.0, 20.0]
    assert p[1]["intensity"] == pytest.approx(164 / 2) and p[1]["source"]["norm"]["exposure"] == 2.0
    assert p[1]["sigma"] == pytest.approx(np.sqrt(164) / 2)


# ---------------------------------------------------------------------------------------------- ILL


def test_ill_flex_three_points_by_hand():
    s = read_scan(DATA / "scan0005")
    assert s.format == "ill" and s.kind == "tas" and len(s) == 9
    pts = scan_points(s)
    # line 41: "1  0.4997  0.0000  3.0002  1.8010  10000000.  0.  2948.94  238. -118.7900  75.2100  1.8087  1.8780 ..."
    p = by_line(pts, 41)
    assert (p["h"], p["k"], p["l"], p["E"]) == (0.4997, 0.0, 3.0002, 1.8010)
    assert (p["counts"], p["monitor"], p["count_time"], p["source"]["temperature"]) == (238, 1e7, 2948.94, 1.8780)
    # line 45: "5  0.4997  0.0000  2.9992  1.4016  10000000.  0.  756.48  193. -119.2300  76.8100"
    p = by_line(pts, 45)
    assert (p["l"], p["E"], p["counts"], p["count_time"]) == (2.9992, 1.4016, 193, 756.48)
    assert p["angles"] == {"a3": -119.23, "a4": 76.81}
    # line 49: "9  0.4994  0.0000  3.0014  1.0010  10000000.  0.  748.87  136."
    p = by_line(pts, 49)
    assert (p["h"], p["E"], p["counts"]) == (0.4994, 1.0010, 136)
    # monitor preset 1e7 (line 14: "COMND: ... MN 10000000"): intensity = counts per 1e7 M1, not per second -
    # the first point counted 2949 s and the last 749 s to the same monitor (a factor ~4 by time)
    assert s.norm.mode == "monitor" and s.norm.channel == "M1" and s.norm.preset == 1e7
    assert [q["intensity"] for q in pts][:2] == [238.0, 341.0]
    assert p["source"]["norm"]["unit"] == "counts / 1e+07 M1"


def test_ill_header():
    s = read_scan(DATA / "scan0005")
    # line 22: "PARAM: AS=   5.72930, BS=   5.72930, CS=   9.61770"; line 23: "AA= 90.0000, BB= 90.0000,CC=120.0000"
    assert s.lattice == {"a": 5.7293, "b": 5.7293, "c": 9.6177, "alpha": 90.0, "beta": 90.0, "gamma": 120.0}
    i = s.instrument
    assert i["name"] == "FLEX" and i["mono_d"] == 3.355 and i["ana_d"] == 3.355        # line 16: DM, DA
    assert i["fixed"] == "Ef" and i["fixed_k"] == 1.54985                              # line 17: FX= 2., KFIX=1.54985
    assert i["fixed_energy"] == pytest.approx(2.072124 * 1.54985 ** 2)
    assert i["senses"] == [-1, 1, -1]                                                  # SM=-1., SS= 1., SA=-1.
    assert i["collimation"] == [300, 60, 600, 600]                                     # line 18: ALF1-4
    assert i["mosaic"] == {"mono": 22.0, "sample": 30.0, "ana": 35.0}                  # ETAM, ETAS, ETAA
    assert s.orientation["a_vector"] == [1, 0, 0] and s.orientation["b_vector"] == [0, 0, 1]   # lines 24-25
    assert s.provenance["scan"] == 54323 and s.provenance["title"] == "20141683-ST_UPd3" and s.provenance["completed"]
    assert any("MN=**********" in n for n in s.notes)                                   # line 34: an overflowed field


def test_ill_without_lattice_is_refused(tmp_path):
    f = tmp_path / "nolat"
    f.write_text("\n".join(ln for ln in (DATA / "scan0005").read_text().splitlines() if not ln.startswith("PARAM: AS=")) + "\n")
    with pytest.raises(DataFileError, match=r"nolat: line 3\d: the header has no lattice: PARAM AS, BS, CS missing"):
        read_scan(f)


def test_ill_truncated(tmp_path):
    f = tmp_path / "cut"
    f.write_text((DATA / "scan0005").read_text()[:-120])
    with pytest.raises(DataFileError, match=r"cut: line 49: \d+ fields where the header names 15 columns: the file is "
                                            "truncated"):
        read_scan(f)


# ---------------------------------------------------------------------------------------------- NIST ICE


def test_ice_bt7_three_points_by_hand():
    s = read_scan(DATA / "scan0004.bt7")
    assert s.format == "ice" and len(s) == 25
    pts = scan_points(s)
    # line 42, columns QX ... E A4 Time Temp Monitor Detector: "1.7  0  0  4.0  58.6292  291.036  2.4787  222780  2";
    # the read-back H K L of that row: 1.69999  0  -2.15367e-05
    p = by_line(pts, 42)
    assert (p["h"], p["k"], p["l"], p["E"]) == (1.69999, 0.0, -2.15367e-05, 4.0)
    assert (p["counts"], p["monitor"], p["count_time"], p["source"]["temperature"]) == (2, 222780, 291.036, 2.4787)
    # line 54: "2  0  0  4.0  70.5095  304.846  2.4659  222780  17" (H = 1.99999)
    p = by_line(pts, 54)
    assert (p["h"], p["counts"], p["count_time"]) == (1.99999, 17, 304.846)
    assert p["angles"]["a4"] == 70.5095
    # line 66 (the last): "2.3  0  0  4.0  83.3147  310.24  2.4457  222780  12" (H = 2.29998)
    p = by_line(pts, 66)
    assert (p["h"], p["counts"], p["count_time"]) == (2.29998, 12, 310.24)
    # "#ScanDescr ... Counts=44556.0:Prefac=5.0:...:CountType=Monitor": the preset 44556 x 5 = 222780 monitor
    assert s.norm.mode == "monitor" and s.norm.preset == 222780 and p["intensity"] == 12.0


def test_ice_header():
    s = read_scan(DATA / "scan0004.bt7")
    assert s.lattice == {"a": 3.81, "b": 3.81, "c": 6.25, "alpha": 90.0, "beta": 90.0, "gamma": 90.0}  # #Lattice
    i = s.instrument
    assert (i["name"], i["fixed"], i["fixed_energy"]) == ("BT7", "Ef", 14.7)            # #FixedE Ef 14.7
    assert i["mono_d"] == 3.35416 and i["ana_d"] == 3.35416                             # #MonoSpacing, #AnaSpacing
    assert s.orientation["a_vector"] == [1, 0, 0] and s.orientation["b_vector"] == [0, 0, 1]   # #Orient 1 0 0 0 0 1
    assert s.provenance["title"] == "Fe1p06Te_4meV_5K_long_SF_1p7_2p3" and s.provenance["completed"]
    assert s.text["FLIP"][0] == "B" and i["polarised"] is True


# ---------------------------------------------------------------------------------------------- NIST ICP


def test_icp_ng5_three_points_by_hand():
    s = read_scan(DATA / "scan0003.ng5")
    assert s.format == "icp" and len(s) == 87
    pts = scan_points(s)
    # line 13: "-1.0750  1.0000  0.0000  4.0000 299.9700  0.69  10"   (Q(x) Q(y) Q(z) E T-act min Counts)
    p = by_line(pts, 13)
    assert (p["h"], p["k"], p["l"], p["E"], p["counts"]) == (-1.075, 1.0, 0.0, 4.0, 10)
    assert p["count_time"] == pytest.approx(0.69 * 60) and p["source"]["temperature"] == 299.97
    # line 56: " 0.0000  1.0000  0.0000  4.0000 300.0000  0.68  1"
    p = by_line(pts, 56)
    assert (p["h"], p["counts"], p["count_time"]) == (0.0, 1, pytest.approx(0.68 * 60))
    # line 99 (the last): " 1.0750  1.0000  0.0000  4.0000 300.0000  0.68  4"
    p = by_line(pts, 99)
    assert (p["h"], p["counts"]) == (1.075, 4)
    # line 1: "'scan0003.ng5' 'Jan  1 2000 00:00' 'Q'  250000.  1  'NEUT'  87  'RAW'": monitor preset 250000 x 1
    assert s.norm.mode == "monitor" and s.norm.preset == 250000 and p["monitor"] == 250000 and p["intensity"] == 4


def test_icp_header():
    s = read_scan(DATA / "scan0003.ng5")
    assert s.lattice == {"a": 3.81, "b": 3.81, "c": 6.25, "alpha": 90.0, "beta": 90.0, "gamma": 90.0}   # line 6
    i = s.instrument
    assert i["collimation"] == [99, 80, 80, 99] and i["mosaic"] == {"mono": 30, "sample": 30, "ana": 30}  # line 4
    assert (i["mono_d"], i["ana_d"], i["fixed"], i["fixed_energy"]) == (3.354, 3.354, "Ef", 5.0)          # line 8
    assert s.orientation["a_vector"] == [1, 0, 0] and s.orientation["b_vector"] == [0, 1, 0]
    assert s.provenance["scan_type"] == "Q" and s.provenance["completed"]


# ---------------------------------------------------------------------------------------------- NICOS
# nicos_escan_time.dat and nicos_qscan_mon.dat were written by a real NICOS 3.12.2 daemon (the test peer of
# tests/nicospeer.py; regenerate with `python tests/make_nicos_scanfile.py`): AsciiScanfileSink's own layout,
# counts from the peer's detector.


def test_nicos_time_preset_three_points_by_hand():
    s = read_scan(DATA / "nicos_escan_time.dat")
    assert s.format == "nicos" and len(s) == 6
    pts = scan_points(s)
    # line 106: "0.8000<TAB>0.8000<TAB>0.0000<TAB>3.0000<TAB>2.923<TAB>2.663<TAB>18.679<TAB>-36.731<TAB>;<TAB>0.500<TAB>500<TAB>12"
    p = by_line(pts, 106)
    assert (p["h"], p["k"], p["l"], p["E"], p["counts"], p["count_time"], p["monitor"]) == (0.8, 0.8, 0.0, 3.0, 12, 0.5, 500)
    assert p["angles"] == {"a3": 18.679, "a4": -36.731}
    # line 107: "0.8000  0.8000  0.0000  4.0000  3.004  2.663  16.538  -35.915  ;  0.500  500  19"
    assert (by_line(pts, 107)["E"], by_line(pts, 107)["counts"]) == (4.0, 19)
    # line 111: "0.8000  0.8000  0.0000  8.0000  3.310  2.663  8.370  -32.375  ;  0.500  500  55"
    assert (by_line(pts, 111)["E"], by_line(pts, 111)["counts"]) == (8.0, 55)
    # "info : qscan(..., t=0.5, ...)": counted by time, 0.5 s per point
    assert s.norm.mode == "time" and s.norm.preset == 0.5 and by_line(pts, 111)["intensity"] == 55
    assert "temperature" not in s.roles                # "t" is NICOS's timer, not a temperature
    i = s.instrument
    assert i["fixed"] == "Ef" and i["fixed_k"] == 2.663488321734659           # tas_scanmode CKF, tas_scanconstant
    assert i["collimation"] == [80, 40, 40, 80] and i["senses"] == [1, -1, 1] and i["mosaic"]["mono"] == 30.0
    assert s.lattice == {"a": 4.0, "b": 4.0, "c": 10.0, "alpha": 90.0, "beta": 90.0, "gamma": 90.0}
    assert s.provenance["scan"] == 1 and s.provenance["completed"]


def test_nicos_monitor_preset():
    s = read_scan(DATA / "nicos_qscan_mon.dat")
    pts = scan_points(s)
    # line 110: "0.9000  0.9000  0.0000  6.0000  3.161  2.663  11.949  -38.989  ;  0.800  800  580"
    p = by_line(pts, 110)
    assert (p["h"], p["k"], p["E"], p["counts"], p["monitor"], p["count_time"]) == (0.9, 0.9, 6.0, 580, 800, 0.8)
    assert s.norm.mode == "monitor" and s.norm.channel == "mon" and s.norm.preset == 800   # "qscan(..., mon=800, ...)"


# ---------------------------------------------------------------------------------------------- bad files


def _broken(tmp_path, name, edit):
    text = HB1A.read_text()
    f = tmp_path / name
    f.write_text(edit(text))
    return f


def test_truncated_spice_file_names_the_line(tmp_path):
    f = _broken(tmp_path, "cut.dat", lambda t: t[:t.index("\n", t.index("    100 ")) - 40])
    with pytest.raises(DataFileError, match=r"cut.dat: line 130: \d+ fields where the header names 24 columns: the "
                                            r"file is truncated"):
        read_scan(f)


def test_spice_without_lattice_is_refused(tmp_path):
    f = _broken(tmp_path, "nolat.dat", lambda t: "\n".join(ln for ln in t.splitlines() if "latticeconstants" not in ln))
    with pytest.raises(DataFileError, match=r"nolat.dat: line 2\d: the header has no '# latticeconstants = "):
        read_scan(f)


def test_spice_without_detector_column_is_refused(tmp_path):
    f = _broken(tmp_path, "nodet.dat", lambda t: t.replace("   detector ", "     counts "))
    with pytest.raises(DataFileError, match=r"nodet.dat: line 30: no 'detector' column"):
        read_scan(f)


def test_a_non_number_names_line_and_column(tmp_path):
    f = _broken(tmp_path, "nan.dat", lambda t: t.replace("    168.000 ", "    16x.000 ", 1))
    with pytest.raises(DataFileError, match=r"nan.dat: line 31: column 'detector': '16x.000' is not a number"):
        read_scan(f)


def test_the_sans_file_is_refused_in_one_line():
    with pytest.raises(DataFileError, match=r"not-tas-grasp-sans.dat: line 1: not a triple-axis format .* begins "
                                            r"'GRASP V.7.04"):
        read_scan(DATA / "not-tas-grasp-sans.dat")
    r = tasai("data", DATA / "not-tas-grasp-sans.dat")
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_sniffing_is_by_content_not_extension(tmp_path):
    f = tmp_path / "renamed.txt"
    shutil.copy(HB1A, f)
    assert read_scan(f).format == "spice"
    g = tmp_path / "fake.dat"
    g.write_text("just some text\n1 2 3\n")
    with pytest.raises(DataFileError, match="not a triple-axis format"):
        read_scan(g)


# ---------------------------------------------------------------------------------------------- several files


def test_common_normalisation_of_mixed_presets(tmp_path):
    a = read_scan(HB1A)
    b = read_scan(DATA / "scan0001.dat")
    n = common_normalisation([a, b])
    assert n.channel == "mcu" and n.preset in (10.0, 600.0)
    n = common_normalisation([a, b], "mcu:60")
    p = scan_points(a, n)[0]
    assert p["intensity"] == pytest.approx(168 * 6) and p["source"]["norm"]["unit"] == "counts / 60 mcu"
    with pytest.raises(UsageError, match="no column 'nosuch'"):
        common_normalisation([a], "nosuch")


def test_folder_reads_and_refuses_with_reasons(tmp_path):
    shutil.copy(HB1A, tmp_path / "a.dat")
    (tmp_path / "notes.txt").write_text("beam time notes\n")
    scans, refused = read_paths([tmp_path])
    assert [Path(s.path).name for s in scans] == ["a.dat"]
    assert [Path(r.path).name for r in refused] == ["notes.txt"] and "not a triple-axis format" in refused[0].reason
    with pytest.raises(DataFileError):
        read_paths([tmp_path / "notes.txt"])      # named on the command line: an error, exit 2


# ---------------------------------------------------------------------------------------------- tasai data


def test_tasai_data_prints_what_it_read():
    r = tasai("data", HB1A)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "spice, 196 points, scan 222" in out
    assert "columns found: h=h, k=k, l=l, E=e, counts=detector, time=time, monitor=mcu, temperature=tsample" in out
    assert "intensity in counts / 10 mcu" in out and "lattice: a=13.6599 b=9.923 c=6.89666" in out
    assert "     31  -0.0002   1.0001  -0.0400   0.0007       168" in out


def test_tasai_data_json():
    r = tasai("data", HB1A, "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    f = doc["files"][0]
    assert f["format"] == "spice" and f["n_points"] == 196 and f["points"][0]["counts"] == 168
    assert f["measurements"][0]["source"]["norm"]["unit"] == "counts / 10 mcu"
    assert doc["normalisation"]["channel"] == "mcu"


# ---------------------------------------------------------------------------------------------- cross-check


def test_spice_reading_agrees_with_tavi_when_installed():
    """Optional cross-check against neutron-tavi's SPICE reader (ORNL's; not a tasai dependency): the same
    columns, to the last digit, on both SPICE files."""
    spice_reader = pytest.importorskip("tavi.data.spice_reader")
    for f in (HB1A, DATA / "scan0001.dat"):
        meta, data, _, _ = spice_reader.read_spice_datafile(f)
        s = read_scan(f)
        for col in ("h", "k", "l", "e", "detector", "time", "mcu"):
            assert np.array_equal(s.data[col], data[col]), (f.name, col)
        assert [float(x) for x in meta["latticeconstants"].split(",")] == list(s.lattice.values())


@pytest.mark.parametrize("name, drop, expect", [
    ("scan0004.bt7", "#Lattice", r"line \d+: the header has no '#Lattice a b c alpha beta gamma' line"),
    ("nicos_escan_time.dat", "Sample_lattice", r"line \d+: the header has no 'Sample_lattice : \(a, b, c\) A' line"),
    ("scan0003.ng5", "Lattice Parameters", r"the header has no lattice"),
])
def test_every_format_refuses_a_header_without_a_lattice(tmp_path, name, drop, expect):
    f = tmp_path / name
    f.write_text("\n".join(ln for ln in (DATA / name).read_text().splitlines() if drop not in ln) + "\n")
    with pytest.raises(DataFileError, match=expect):
        read_scan(f)


def test_a_nicos_file_cut_mid_row_names_the_line(tmp_path):
    text = (DATA / "nicos_escan_time.dat").read_text()
    f = tmp_path / "cut.dat"
    f.write_text(text[:text.index("0.8000\t0.8000\t0.0000\t5.0000") + 20])
    with pytest.raises(DataFileError, match=r"cut.dat: line 108: \d+ fields where the header names 11 columns: the file "
                                            "is truncated"):
        read_scan(f)

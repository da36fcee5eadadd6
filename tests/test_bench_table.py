"""README's benchmark table is generated from the committed results, and the two agree."""
from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from tasai.bench import BenchOutput, parse_seeds, seed_spec, summarise, wilson_interval
from tasai.bench import table


def test_wilson_interval_solves_the_score_equation():
    """The Wilson bounds are the two roots p of (p - k/n)^2 = z^2 p (1 - p) / n (solved here as a quadratic)."""
    z = 1.959963984540054
    for k, n in [(0, 5), (4, 5), (5, 5), (27, 40), (39, 40), (1, 20000)]:
        ph = k / n
        a, b, c = 1 + z * z / n, -(2 * ph + z * z / n), ph * ph
        roots = sorted(np.roots([a, b, c]).real)
        lo, hi = wilson_interval(k, n)
        assert lo == pytest.approx(max(0.0, roots[0]), abs=1e-9) and hi == pytest.approx(min(1.0, roots[1]), abs=1e-9)
    assert wilson_interval(0, 5)[0] == 0 and wilson_interval(5, 5)[1] == 1
    with pytest.raises(ValueError):
        wilson_interval(6, 5)


def test_seed_spec_round_trips():
    for s in ([0, 1, 2, 3, 4], [0, 2, 3, 7], list(range(40)), [5]):
        assert parse_seeds(seed_spec(s)) == s
    assert seed_spec(list(range(40))) == "0-39"


def test_summary_counts_yes_no_metrics_and_names_the_seeds():
    runs = [{"policy": "a", "seed": s, "ok": s != 2, "t": float(s), "success": s < 3} for s in range(5)]
    runs.append({"policy": "a", "seed": 5, "ok": True, "t": None, "success": None})
    s = summarise(BenchOutput(runs=runs, noise_model="x", metrics=["ok", "t"]))["a"]
    assert s["ok"]["count"] == "5/6" and (s["ok"]["k"], s["ok"]["n"]) == (5, 6)
    assert s["ok"]["ci95"] == pytest.approx(list(wilson_interval(5, 6)))
    assert s["t"]["median"] == 2.0 and s["t"]["seeds"] == [0, 1, 2, 3, 4]     # seed 5 has no value
    assert s["success"] == "3/5" and s["success_seeds"] == [0, 1, 2, 3, 4]
    assert s["success_ci95"] == pytest.approx(list(wilson_interval(3, 5)))


def test_result_documents_record_how_they_were_made(tmp_path):
    """A bench's JSON holds the command (which the CLI parses back), the git commit, the date and the machine."""
    from tasai.bench import dump_json, run_benchmark
    from tasai.cli import build_parser
    path = str(tmp_path / "trap.json")
    _, _, doc = run_benchmark("trap", [0, 1], ['policies=["none"]'], json_path=path)
    dump_json(doc, path)
    d = json.loads(open(path).read())
    prov = d["provenance"]
    import subprocess
    inside = subprocess.run(["git", "rev-parse", "--is-inside-work-tree"], cwd=Path(__file__).parent,
                            capture_output=True, text=True).stdout.strip() == "true"
    if inside:                                    # a git checkout: the commit that ran
        assert re.fullmatch(r"[0-9a-f]{40}", prov["git_commit"] or "")
    else:                                         # an unpacked archive: no commit is invented
        assert prov["git_commit"] is None and prov["git_dirty"] is None
    assert prov["load_average_start"] is None or len(prov["load_average_start"]) == 3
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", prov["date_utc"])
    assert prov["machine"]["cpu_count"] >= 1 and prov["machine"]["python"]
    import shlex
    argv = shlex.split(prov["command"])
    assert argv[:3] == ["tasai", "bench", "trap"]
    args = build_parser().parse_args(argv[1:])
    assert parse_seeds(args.seeds) == [0, 1] and args.set == ['policies=["none"]'] and args.json == path
    assert d["seeds"] == [0, 1] and d["summary"]["none"]["success"].endswith("/2")


def test_readme_table_matches_the_committed_results():
    """README's block between the markers is exactly what `tasai bench table` makes of benchmarks/results/,
    and every cell has a result behind it (a hand-typed table, or one left stale after a re-run, fails)."""
    text = table.README.read_text()
    block = table.readme_block(text)
    assert block is not None, "README has no generated benchmark table (run `tasai bench table`)"
    assert block == table.render(), "README's benchmark table differs from benchmarks/results (run `tasai bench table`)"
    assert table.missing() == []
    for stem, doc in table.load_all().items():
        prov = doc.get("provenance") or {}
        assert prov.get("command", "").startswith(f"tasai bench {doc['benchmark']} "), stem
        assert prov.get("git_commit") and prov.get("date_utc") and prov.get("machine"), stem
        assert f"--json benchmarks/results/{stem}.json" in prov["command"], stem


def test_table_check_catches_a_changed_result(tmp_path):
    """Change one committed figure: `tasai bench table --check` fails (exit 1) until the table is regenerated."""
    from tasai.cli import main
    res = tmp_path / "results"
    shutil.copytree(table.RESULTS, res)
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{table.BEGIN}\n{table.END}\n\ntail\n")
    assert main(["bench", "table", "--results", str(res), "--readme", str(readme), "--check"]) == 1
    assert main(["bench", "table", "--results", str(res), "--readme", str(readme)]) == 0
    assert main(["bench", "table", "--results", str(res), "--readme", str(readme), "--check"]) == 0
    assert readme.read_text().endswith("\n\ntail\n")
    p = res / "ghost-optic.json"
    doc = json.loads(p.read_text())
    doc["summary"]["max_disagreement"]["time_to_decisive"]["median"] += 1
    p.write_text(json.dumps(doc))
    assert main(["bench", "table", "--results", str(res), "--readme", str(readme), "--check"]) == 1


def test_table_says_when_a_result_is_missing(tmp_path):
    (tmp_path / "r").mkdir()
    block = table.render(tmp_path / "r")
    assert "NO RESULT (ghost-optic.json missing)" in block
    assert "NO RESULT (blind.json missing)" in block       # the blind row is a result like the others now
    assert len(table.missing(tmp_path / "r")) == len(table.ROWS) + len(table.TARGETS)
    assert not math.isnan(len(block))


def test_headline_seeds_come_from_the_priors_not_the_truth():
    """The ghost-optic and bilayer headline seeds are the same whatever the hidden truth is (they are drawn
    from the candidates' priors), they sit where the priors put the branch, and seeds=paper restores the
    paper's truth-placed seeds."""
    from tasai.bench.ghost_optic import apply_seed_rule, load_example
    from tasai.errors import UsageError
    for name, truth_key, moved in (("ghost_optic", "E_ac", 6.5), ("bilayer", "J_par", 2.6)):
        raw = load_example(name, None)
        paper = [list(s) for s in raw["seeds"]]
        a = apply_seed_rule(raw, "prior", "x")
        raw2 = load_example(name, None)
        raw2["instrument"]["truth"]["params"][truth_key] = moved
        b = apply_seed_rule(raw2, "prior", "x")
        assert a == b and len(a) == len(paper) and a != paper
        assert [s[0] for s in a] == [s[0] for s in paper]          # the same columns, other energies
        assert apply_seed_rule(load_example(name, None), "paper", "x") == paper
    # ghost-optic: E_ac prior 5.4 +- 0.6 -> the (k - 1/2)/4 quantiles of the peak position
    from scipy.stats import norm
    raw = load_example("ghost_optic", None)
    got = [e for _, e in apply_seed_rule(raw, "prior", "x")]
    want = 5.4 + 0.6 * norm.ppf([0.125, 0.375, 0.625, 0.875])
    assert np.allclose(got, want, atol=0.1)
    with pytest.raises(UsageError, match="bench.x.seeds"):
        apply_seed_rule(load_example("bilayer", None), "truth", "bench.x.seeds")


def test_pilot_symmetry_seeds_follow_the_highest_prior_not_a_name():
    from tasai.bench.pilot import Protocol, _config
    base = _config("symmetry-seeded", 0, Protocol())
    m1 = _config("symmetry-seeded", 0, Protocol(overrides=["models.M1.prior=0.75", "models.M4.prior=0.05"]))
    assert base.seeds != m1.seeds and len(base.seeds) == len(m1.seeds) == 3
    # the same seeds when M4 keeps the highest prior under another distribution of the rest
    other = _config("symmetry-seeded", 0, Protocol(overrides=["models.M1.prior=0.15", "models.M2.prior=0.05"]))
    assert other.seeds == base.seeds


def test_every_readme_table_is_generated_or_declared_reference():
    """Issue 29 item 4: README's "Stopping" table is generated from committed results, and no table of README.md
    or benchmarks/results/README.md holds a figure outside a generated block."""
    text = table.README.read_text()
    assert table.readme_block(text, table.STOP_BEGIN, table.STOP_END) == table.render_stopping()
    assert "NO RESULT" not in table.render_stopping()
    assert table.readme_problems(table.RESULTS, None) == []


def test_a_hand_typed_figure_is_caught(tmp_path, capsys):
    """Plant a typed figure three ways; each is caught: in a generated block (`--check` differs), in a new table
    outside the blocks (not declared), and in a reference table (a cell that looks measured)."""
    from tasai.cli import main
    good = table.README.read_text()
    readme = tmp_path / "README.md"
    args = ["bench", "table", "--results", str(table.RESULTS), "--readme", str(readme), "--check"]
    readme.write_text(good)
    assert main(args) == 0
    block = table.readme_block(good, table.STOP_BEGIN, table.STOP_END)
    row = block.splitlines()[2]
    typed = re.sub(r"\| (\d+) s \|", lambda m: f"| {int(m.group(1)) + 1} s |", row, count=1)
    assert typed != row
    readme.write_text(good.replace(row, typed))
    assert main(args) == 1
    planted = "\n\n| pilot | stops at |\n|---|---|\n| typed by hand | 45 |\n"
    readme.write_text(good + planted)
    assert main(args) == 1
    assert any("outside the generated blocks" in p for p in table.unbacked_tables(good + planted))
    ref = good.replace("| `budget` | `run.budget` measurements are done (the pilot: 90) |",
                       "| `budget` | `run.budget` measurements are done (the pilot: 90, in 5829 s) |")
    assert ref != good
    assert [p for p in table.unbacked_tables(ref) if "'5829 s'" in p]
    readme.write_text(ref)
    assert main(args) == 1


def test_rival_unknowns_are_free_within_priors_not_centred_on_the_truth():
    """Issue 29 item 1: in the headline every unknown of ghost-optic's and bilayer's candidates that the truth
    also has is free, with a prior not centred on the truth's value; ``rival=fixed`` is the paper's protocol
    (the truth's values) and is said so in the notes."""
    from tasai.bench.ghost_optic import FIXED_RIVALS, apply_rival_rule, load_example, rival_note
    from tasai.config import load_config
    for name, bench in (("ghost_optic", "ghost-optic"), ("bilayer", "bilayer")):
        raw = load_example(name, None)
        cfg, _ = load_config(data=raw)
        truth = cfg.instrument.truth.params
        for m in cfg.models:
            for k in FIXED_RIVALS[bench].get(m.name, {}):
                p = m.params[k]
                if k == "z_perp":          # the bilayer hypothesis itself (one neighbour across), not an unknown
                    assert p.fixed
                    continue
                assert not p.fixed and p.prior_mean is not None, (name, m.name, k)
                assert abs(p.prior_mean - truth[k]) >= 0.5 * p.prior_sigma, (name, m.name, k)
                assert p.min < truth[k] < p.max
        fixed = apply_rival_rule(raw, "fixed", bench)
        cfg_f, _ = load_config(data=raw)
        for m in cfg_f.models:
            for k, v in fixed.get(m.name, {}).items():
                assert m.params[k].fixed and m.params[k].value == truth[k] == v
        assert "labelled variant" in rival_note("fixed", fixed, cfg_f)
        assert "not centred on the truth" in rival_note("free", {}, cfg)


def test_blind_family_target_needs_every_scenario_and_the_truth_absent_row_no_worse_than_loggp(tmp_path):
    """Issue 29: the family target is met only with every scenario present, the family hybrid below 0.20 in
    >= 4/5 and the truth-absent hybrid's median final error at most enhanced Log-GP's on each."""
    from tasai.bench import BenchOutput, summarise

    def doc(sc, fam_ok, absent, loggp):
        runs = []
        for seed in range(5):
            for m, err in (("hybrid", 0.1 if seed < fam_ok else 0.3), ("hybrid_truth_absent", absent),
                           ("enhanced_loggp", loggp)):
                runs.append({"policy": f"{sc}/{m}", "scenario": sc, "method": m, "seed": seed, "final_error": err,
                             "success": err < 0.2, "measurements_to_threshold": 100 if err < 0.2 else None,
                             "handed_back_at": [30] if m == "hybrid_truth_absent" else None})
        out = BenchOutput(runs=runs, noise_model="poisson", metrics=["measurements_to_threshold", "final_error"])
        return {"benchmark": "blind", "seeds": list(range(5)), "runs": runs, "summary": summarise(out),
                "config": {"candidates": "family", "threshold": 0.2, "budget": 300}}
    res = tmp_path / "r"
    res.mkdir()

    def write(**over):
        for sc in table.BLIND_FAMILY_SCENARIOS:
            fam_ok, absent, loggp = over.get(sc, (5, 0.40, 0.42))
            (res / f"blind-family-{sc}.json").write_text(json.dumps(doc(sc, fam_ok, absent, loggp)))
    write()
    text, ok = table._t_blind_family(table.Results(res))
    assert ok and "5/5" in text
    write(gap_mode=(5, 0.45, 0.42))                   # truth absent worse than enhanced Log-GP on one scenario
    assert not table._t_blind_family(table.Results(res))[1]
    write(two_branches=(3, 0.40, 0.42))               # family below 0.20 in 3/5 only
    assert not table._t_blind_family(table.Results(res))[1]
    write()
    (res / "blind-family-weak_signal.json").unlink()  # a scenario not run: not met, and said so
    text, ok = table._t_blind_family(table.Results(res))
    assert not ok and "weak_signal not run" in text
    assert "handed back to enhanced Log-GP in 5/5" in table._blind_family(table.Results(res))

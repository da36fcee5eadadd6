#!/bin/sh
# `tasai bench latency` of two checkouts back to back on the same machine, each in its own environment:
#
#   benchmarks/latency-before-after.sh BEFORE_PYTHON AFTER_PYTHON [OUTDIR]
#
# BEFORE_PYTHON / AFTER_PYTHON: the python of a venv with that checkout installed (pip install -e), e.g. a
# `git worktree add` of the old commit.  Runs before, after, before, after (pairs cancel slow drifts of the
# machine's load), prints `uptime` beside each table and keeps every table and JSON document in OUTDIR
# (default ./latency-before-after).  One BLAS/OpenMP thread, as the README asks.  Then, for both, the rows the
# old bench lacks (latency-ab-extra.py: a whole 300-point run's CPU per suggestion and a digest of its picks,
# the full-data fit at N = 100/300/1000) into OUTDIR/extra.txt.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
if [ $# -lt 2 ]; then
    echo "usage: $0 BEFORE_PYTHON AFTER_PYTHON [OUTDIR]" >&2
    exit 2
fi
before=$1
after=$2
out=${3:-latency-before-after}
for py in "$before" "$after"; do
    if ! "$py" -c "import tasai" 2>/dev/null; then
        echo "$0: $py cannot import tasai (a venv python with the checkout installed is needed)" >&2
        exit 2
    fi
done
mkdir -p "$out"
out=$(cd "$out" && pwd)
# run from the output folder: `python -m` puts the working directory first on sys.path, so started inside a
# checkout it would import that checkout's tasai instead of the one installed in the given environment
cd "$out"
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
for round in 1 2; do
    for side in before after; do
        if [ "$side" = before ]; then py=$before; else py=$after; fi
        log="$out/$side-$round.txt"
        {
            echo "== $side (round $round): tasai from $("$py" -c 'import tasai, pathlib; print(pathlib.Path(tasai.__file__).parent.parent)')"
            echo "uptime before: $(uptime)"
            "$py" -m tasai bench latency --seeds 0 --json "$out/$side-$round.json"
            echo "uptime after: $(uptime)"
        } > "$log" 2>&1 || { cat "$log"; echo "$0: the $side bench failed" >&2; exit 1; }
        grep -v '^  \.\. ' "$log"
    done
done
extra="$here/latency-ab-extra.py"
for side in before after; do
    if [ "$side" = before ]; then py=$before; else py=$after; fi
    echo "uptime: $(uptime)"
    "$py" "$extra" "$side"
done | tee "$out/extra.txt"

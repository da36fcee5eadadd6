#!/usr/bin/env bash
# The bench `llm` rows on a local model (issue 32), constrained and unconstrained, same model file:
#   benchmarks/local-llm-rows.sh ghost-optic [SEEDS] [constrained|unconstrained|both]
#   benchmarks/local-llm-rows.sh bilayer 0-4 both
# Three `gguf` members on SmolLM2-135M-Instruct Q4_1 (tests/local_model.py prepares it) at temperatures 0, 0.5
# and 1, each running llama.cpp's llama-server as a loopback child (tests/llama_server.py builds it):
#   constrained   -> benchmarks/results/BENCH-llm-local.json (rows max_disagreement and llm; json_schema grammar)
#   unconstrained -> benchmarks/results/BENCH-llm-local-unconstrained.json (row llm; constrain=false: the same
#                    runtime, prompt and model, the reply free after the prefix '{"mode": "')
# Then `tasai bench table` regenerates README's block.  Run from the checkout with its venv active; it runs
# under nice (the machine may be shared).  Minutes per seed: see docs/local-llm.md.
set -euo pipefail
cd "$(dirname "$0")/.."
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
bench="${1:?bench: ghost-optic, bilayer or trap}"
seeds="${2:-0-4}"
which="${3:-both}"
model="$(python tests/local_model.py)"
server="$(python tests/llama_server.py)"
extra=()
rules='"max_disagreement"'
case "$bench" in
    ghost-optic) ;;
    bilayer) extra=(--set bound=false --set ceiling_draws=0) ;;   # as docs/audit.md's earlier local rows
    trap) rules='"max_disagreement","max_disagreement_all"' ;;   # the committee's menu is the all-competitor one
    *) echo "unknown bench $bench" >&2; exit 2 ;;
esac
members() {   # $1 = true|false (constrain)
    local out="" t
    for t in 0.0 0.5 1.0; do
        out+="${out:+, }{provider=\"gguf\", options={model=\"$model\", runtime=\"llama-server\", server=\"$server\", "
        out+="constrain=$1, threads=1, temperature=$t, max_tokens=512, reply_prefix='{\"mode\": \"', timeout=400}}"
    done
    echo "[$out]"
}
if [ "$which" = constrained ] || [ "$which" = both ]; then
    nice -n 10 tasai bench "$bench" --seeds "$seeds" "${extra[@]}" \
        --set "policies=[$rules,\"llm\"]" --set "llm_members=$(members true)" \
        --set 'overrides=["audit.committee.timeout=400"]' --json "benchmarks/results/$bench-llm-local.json"
fi
if [ "$which" = unconstrained ] || [ "$which" = both ]; then
    nice -n 10 tasai bench "$bench" --seeds "$seeds" "${extra[@]}" \
        --set 'policies=["llm"]' --set "llm_members=$(members false)" \
        --set 'overrides=["audit.committee.timeout=400"]' --json "benchmarks/results/$bench-llm-local-unconstrained.json"
fi
tasai bench table

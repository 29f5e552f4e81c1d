#!/usr/bin/env bash
# CI gate: re-certify the committed quick-trained pendulum checkpoint and compare it with the
# committed baseline certificate; fails (exit 1) when rho shrank by more than 2%, the certified volume
# fraction dropped beyond its sampling noise, an evidence level dropped, or the conditions differ
# (configs/ci/README.md). Deterministic: fixed seeds and box/step budgets
# only (--no-time-limits), so the result does not depend on the machine's speed. The candidate's
# stored proof is replayed by certify.check (independent of the search code) before the comparison.
# Usage: certify/ci_gate.sh            (PYTHON=.venv/bin/python certify/ci_gate.sh in CI)
#        certify/ci_gate.sh --rebaseline   (rewrite configs/ci/baseline.json after an intended change)
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python}"
CKPT=configs/ci/pendulum_adapted.pt
BASELINE=configs/ci/baseline.json
ARGS=(--ckpt "$CKPT" --system pendulum --time continuous --quick --no-time-limits --seed 0 --no-progress)
if [[ "${1:-}" == "--rebaseline" ]]; then
    "$PY" -m certify.run "${ARGS[@]}" --out "$BASELINE"
    exit 0
fi
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$PY" -m certify.run "${ARGS[@]}" --out "$tmp/candidate.json"
"$PY" -m certify.gate --check --baseline "$BASELINE" --candidate "$tmp/candidate.json" --tolerance 0.02

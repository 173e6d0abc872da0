#!/usr/bin/env bash
# Long fuzz runs of the seeded harnesses (stable Rust, no extra tools).
#
#   fuzz/run.sh [ITERS] [SEED]
#
# ITERS: iterations per harness (default 200000); SEED shifts every seed,
# so successive runs explore new inputs (default: the Unix time). Builds with
# the test profile (opt-level 2, the build CI already has); FUZZ_RELEASE=1
# builds in release instead. The reader, store and job-spec harnesses run in a child capped at
# 3 GiB of address space (ulimit -v), so an unbounded allocation aborts it.
# A failure names its seed: rerun with that SEED to replay it. Record the
# iteration counts and every crash in docs/reliability.md.
set -euo pipefail
cd "$(dirname "$0")/.."
iters=${1:-200000}
seed=${2:-$(date +%s)}
export PARAVOL_FUZZ_ITERS=$iters PARAVOL_FUZZ_SEED=$seed
echo "fuzz: $iters iterations per harness, seed $seed"
run() {
  local started=$SECONDS
  echo "== $*"
  cargo test ${FUZZ_RELEASE:+--release} "$@"
  echo "   $((SECONDS - started)) s"
}
run -p paravol-proto --test fuzz_peer -- fuzz_
run -p paravol-common --test peer_protocol -- fuzz_
run -p paravol-common --test fuzz_inputs -- fuzz_
echo "fuzz: all harnesses passed ($iters iterations each, seed $seed)"

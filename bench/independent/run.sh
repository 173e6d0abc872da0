#!/bin/sh
# Independent check of paravol's pixels against bench/independent/indep.py,
# an f64 renderer written from docs/conventions.md. See README.md.
#
#   bash bench/independent/run.sh [--quick] [--only SUBSTR]... [--json FILE]
#
# Works from any directory. PARAVOL overrides the binary (default
# <repo>/target/release/paravol). Scratch files go to ${TMPDIR:-/tmp}/indep-PID
# and are removed at exit (INDEP_KEEP=1 keeps them). Exits non-zero when any
# case fails.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
PARAVOL=${PARAVOL:-$repo/target/release/paravol}
export PARAVOL
python3 -c 'import numpy' 2>/dev/null || python3 -m pip install --quiet numpy
scratch=${TMPDIR:-/tmp}/indep-$$
mkdir -p "$scratch"
if [ "${INDEP_KEEP:-}" = 1 ]; then
    echo "scratch kept in $scratch" >&2
else
    trap 'rm -rf "$scratch"' EXIT
    trap 'exit 130' INT TERM
fi
status=0
python3 "$here/compare.py" --root "$scratch" "$@" || status=$?
exit $status

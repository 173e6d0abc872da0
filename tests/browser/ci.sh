#!/usr/bin/env bash
# The browser test of the dashboard against a real cluster, for CI.
#
# Usage:
#   tests/browser/ci.sh [PARAVOL]
#     PARAVOL   the binary to run (default target/debug/paravol)
#   Environment:
#     OUT=DIR       where the screenshot and DOM go (default target/browser)
#     WORKERS=N     workers to start (default 3)
#
# Starts a coordinator with --listen-http on 127.0.0.1 and N workers (all
# in a fresh temporary directory), submits a job long enough to still be
# running when the page clicks Cancel (an ActiveRay orbit of the capsid
# scene that moves cells between the workers), and runs
# tests/browser/dashboard.sh against it. Every process is stopped on exit,
# also on failure. Prints "skipped: <why>" and exits 0 when chromium cannot
# be installed (dashboard.sh decides); exits 1 when a check fails.
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
paravol="${1:-$root/target/debug/paravol}"
workers="${WORKERS:-3}"
export OUT="${OUT:-$root/target/browser}"

if [[ ! -x "$paravol" ]]; then
    echo "no paravol binary at $paravol (run cargo build first, or pass its path)" >&2
    exit 2
fi

if ! command -v curl >/dev/null; then
    echo "skipped: curl (which submits the job) is not installed"
    exit 0
fi

dir="$(mktemp -d)"
pids=()
cleanup() {
    for pid in "${pids[@]}"; do
        kill "$pid" 2>/dev/null || true
    done
    for pid in "${pids[@]}"; do
        wait "$pid" 2>/dev/null || true
    done
    rm -rf "$dir" 2>/dev/null || true
    return 0
}
trap cleanup EXIT

# The coordinator prints `listening on ADDR` then `dashboard on http://ADDR/`.
mkfifo "$dir/addr"
PARAVOL_LOG=info "$paravol" coordinator --insecure --print-addr \
    --listen 127.0.0.1:0 --listen-http 127.0.0.1:0 \
    --state-dir "$dir/state" --data-root "$dir" \
    >"$dir/addr" 2>"$dir/coordinator.log" &
pids+=($!)
exec 3<"$dir/addr"
read -r -t 30 grpc_line <&3 || { echo "the coordinator did not start:" >&2; tail -n 5 "$dir/coordinator.log" >&2; exit 1; }
read -r -t 30 http_line <&3 || { echo "the coordinator printed no dashboard address" >&2; exit 1; }
grpc="http://${grpc_line#listening on }"
url="${http_line#dashboard on }"

for i in $(seq 0 $((workers - 1))); do
    PARAVOL_LOG=info PARAVOL_HEARTBEAT_MS=200 "$paravol" worker --insecure \
        --coordinator "$grpc" --name "w$i" --threads 1 \
        --listen-grpc 127.0.0.1:0 --listen-quic 127.0.0.1:0 --data-root "$dir" \
        >/dev/null 2>"$dir/worker-$i.log" &
    pids+=($!)
done

# Wait until every worker can take work, so the job starts on all of them.
for _ in $(seq 1 300); do
    ready="$(curl -sf "${url}api/snapshot" | grep -o '"state":"idle"' | wc -l || true)"
    [[ "$ready" -ge "$workers" ]] && break
    sleep 0.1
done

cat >"$dir/job.toml" <<'EOF'
name = "browser test: capsid orbit"
[dataset]
scene = "capsid"
size = 128
[image]
width = 256
height = 256
[camera]
projection = "perspective"
[path]
kind = "orbit"
axis = "y"
step_deg = 1.0
frames = 2000
distance = 2.4
elevation_deg = 15.0
[execution]
algorithm = "activeray"
tile_size = 16
cell_size = 16
cache_per_worker = "8MiB"
frames_per_phase = 8
EOF
reply="$(curl -sf -X POST --data-binary @"$dir/job.toml" "${url}api/jobs")" || {
    echo "the job was refused: $(curl -s -X POST --data-binary @"$dir/job.toml" "${url}api/jobs")" >&2
    exit 1
}
echo "submitted: $reply; dashboard at $url" >&2

"$here/dashboard.sh" "$url"

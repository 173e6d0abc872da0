#!/usr/bin/env bash
# Smoke test of the container deployment: builds the images, makes the
# cluster's certificates (deploy/docker/pki.sh: a CA and the coordinator's
# certificate from `paravol cert`, a join token for the workers), starts
# compose.yaml (one coordinator, three workers on a user network, mutual
# TLS on every link; the host's CLI uses a user certificate), waits for
# the three workers, submits a small capsid job over gRPC and again over QUIC
# from the host with `paravol submit`, checks that all frames arrive, that
# they are byte-identical to a single-process `paravol render` of the same
# job, then `docker stop`s one worker: it must leave the cluster and exit 0,
# and a third job must run on the two left. Everything is
# torn down on exit, also on failure or Ctrl-C; the exit status is non-zero
# on any failure.
#
#   deploy/docker/smoke.sh [--no-build] [--binary PATH] [--keep-logs DIR]
#
#   --no-build       reuse the images from an earlier deploy/docker/build.sh
#   --binary PATH    build the images from this binary (e.g. the optimised
#                    dev build target/debug/paravol) instead of a release
#                    build; also the host's CLI
#   --keep-logs DIR  write every container's log to DIR before teardown
#
# Environment: PARAVOL_SMOKE_TIMEOUT (seconds to wait for the workers, and
# for each job, default 60).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
build=1
keep_logs=""
binary=""
while [ $# -gt 0 ]; do
    case "$1" in
        --no-build) build=0 ;;
        --binary) binary="${2:?--binary needs a path}"; shift ;;
        --keep-logs) keep_logs="${2:?--keep-logs needs a directory}"; shift ;;
        -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "${BASH_SOURCE[0]}"; exit 0 ;;
        *) echo "smoke.sh: unknown argument '$1'" >&2; exit 2 ;;
    esac
    shift
done

timeout_s="${PARAVOL_SMOKE_TIMEOUT:-60}"
started=$(date +%s.%N)
elapsed() { awk -v a="$started" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }
say() { echo "smoke [$(elapsed) s] $*"; }
fail() { say "FAIL: $*"; exit 1; }

# Compose v2 if present, else v1.
if docker compose version >/dev/null 2>&1; then
    compose_cmd=(docker compose)
elif command -v docker-compose >/dev/null 2>&1; then
    compose_cmd=(docker-compose)
else
    fail "neither 'docker compose' nor 'docker-compose' is installed"
fi

# A project of its own, so the test never touches another cluster.
export COMPOSE_PROJECT_NAME="pvsmoke$$"
export PARAVOL_CLUSTER="$COMPOSE_PROJECT_NAME"
export PARAVOL_SUBNET="${PARAVOL_SUBNET:-172.30.$((100 + $$ % 100))}"
compose() { "${compose_cmd[@]}" -f "$here/compose.yaml" "$@"; }

work="$(mktemp -d "${TMPDIR:-/tmp}/paravol-smoke.XXXXXX")"
cleanup() {
    local rc=$?
    set +e
    if [ "$rc" != 0 ] || [ -n "$keep_logs" ]; then
        local dir="${keep_logs:-$work/logs}"
        mkdir -p "$dir"
        for c in coordinator worker1 worker2 worker3; do
            docker logs "$PARAVOL_CLUSTER-$c" >"$dir/$c.log" 2>&1
        done
        if [ "$rc" != 0 ]; then
            for c in coordinator worker1 worker2 worker3; do
                echo "---- last lines of $c"
                tail -n 15 "$dir/$c.log"
            done
        fi
    fi
    compose down --volumes --remove-orphans --timeout 10 >/dev/null 2>&1
    rm -rf "$work"
    if [ "$rc" = 0 ]; then
        say "PASS (torn down)"
    else
        say "FAILED with status $rc (torn down)"
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

if [ "$build" = 1 ]; then
    say "building the images${binary:+ from $binary}"
    "$here/build.sh" ${binary:+--binary "$binary"} >"$work/build.log" 2>&1 || { cat "$work/build.log"; fail "build.sh failed"; }
fi
paravol="${binary:-$repo/target/release/paravol}"
[ -x "$paravol" ] || fail "no host binary at $paravol"
# The certificates: the coordinator is dialled by its container name.
export PARAVOL_PKI="$work/pki"
"$here/pki.sh" "$PARAVOL_PKI" --name "$PARAVOL_CLUSTER-coordinator" --paravol "$paravol" 2>/dev/null \
    || fail "pki.sh failed"
export PARAVOL_CA="$PARAVOL_PKI/user/ca.pem" PARAVOL_CERT="$PARAVOL_PKI/user/user.pem" \
    PARAVOL_KEY="$PARAVOL_PKI/user/user.key"
for image in paravol-coordinator:latest paravol-worker:latest; do
    docker image inspect "$image" >/dev/null 2>&1 || fail "image $image is missing (run build.sh)"
done

say "starting the cluster (project $COMPOSE_PROJECT_NAME, subnet $PARAVOL_SUBNET.0/24)"
compose up -d >"$work/up.log" 2>&1 || { cat "$work/up.log"; fail "compose up failed"; }
published="$(compose port coordinator 7700 | tail -n 1)"
[ -n "$published" ] || fail "the coordinator's port is not published"
url="https://$published"
export PARAVOL_COORDINATOR="$url"
say "coordinator at $url"

# Three workers registered with a live lease.
deadline=$(( $(date +%s) + timeout_s ))
while :; do
    listing="$("$paravol" workers --coordinator "$url" 2>/dev/null || true)"
    n=$(grep -c ' ready ' <<<"$listing" || true)
    [ "$n" -ge 3 ] && break
    [ "$(date +%s)" -lt "$deadline" ] || fail "only $n of 3 workers registered within $timeout_s s"
    sleep 0.5
done
say "3 workers registered:"
sed 's/^/    /' <<<"$listing"
for i in 1 2 3; do
    # Its name is the one in the certificate it joined with.
    grep -q " $PARAVOL_CLUSTER-worker$i " <<<"$listing" \
        || fail "worker$i is not listed under its certificate's name"
done

# The reference: the same job in one process on the host.
job_base="$here/smoke-job.toml"
frames=$(sed -n 's/^frames *= *\([0-9]*\).*/\1/p' "$job_base")
sed -n '/^\[path\]/,$p' "$job_base" | sed '1d' >"$work/path.toml"
"$paravol" render --scene capsid --size 64 --image 128x128 --path "$work/path.toml" \
    --no-gif --out "$work/reference" >"$work/render.log" 2>&1 \
    || { cat "$work/render.log"; fail "paravol render failed"; }

for transport in grpc quic; do
    job="$work/job-$transport.toml"
    { cat "$job_base"; printf '\n[execution]\ntransport = "%s"\n' "$transport"; } >"$job"
    out="$work/out-$transport"
    say "submitting the job over $transport"
    if ! timeout "$timeout_s" "$paravol" submit "$job" --coordinator "$url" --out "$out" \
        >"$work/submit-$transport.log" 2>&1; then
        cat "$work/submit-$transport.log"
        fail "paravol submit ($transport) failed or timed out"
    fi
    summary="$(grep 'finished:' "$work/submit-$transport.log" || true)"
    [ -n "$summary" ] || { cat "$work/submit-$transport.log"; fail "no summary from submit ($transport)"; }
    say "  $summary"
    grep -q ', 0 lost' <<<"$summary" || fail "the $transport job lost a worker"
    for ((f = 0; f < frames; f++)); do
        name=$(printf 'frame_%04d.png' "$f")
        [ -s "$out/$name" ] || fail "$transport: $name did not arrive"
        cmp -s "$out/$name" "$work/reference/$name" \
            || fail "$transport: $name differs from the single-process render"
    done
    [ -s "$out/animation.gif" ] || fail "$transport: animation.gif did not arrive"
    say "  $frames frames and animation.gif arrived, byte-identical to paravol render"
done

# docker stop: SIGTERM to PID 1 in the container. The worker tells the
# coordinator it leaves and exits 0 well before the grace period ends; the
# coordinator drops it at once (no wait for the lease) and the next job runs
# on the two that remain.
victim="$PARAVOL_CLUSTER-worker3"
t0=$(date +%s.%N)
docker stop --time 10 "$victim" >/dev/null
stop_s=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')
code=$(docker inspect --format '{{.State.ExitCode}}' "$victim")
[ "$code" = 0 ] || fail "$victim exited with $code after docker stop (SIGKILLed or crashed)"
docker logs "$victim" 2>&1 | grep -c 'left the cluster' >/dev/null || fail "$victim did not leave the cluster on SIGTERM"
say "docker stop $victim: left the cluster and exited 0 in $stop_s s"
n=$("$paravol" workers --coordinator "$url" | grep -c ' ready ' || true)
[ "$n" = 2 ] || fail "the coordinator still lists $n workers right after the stop"
job="$work/job-after-stop.toml"
{ cat "$job_base"; printf '\n[execution]\ntransport = "grpc"\n'; } >"$job"
timeout "$timeout_s" "$paravol" submit "$job" --coordinator "$url" --out "$work/out-after-stop" \
    >"$work/submit-after-stop.log" 2>&1 \
    || { cat "$work/submit-after-stop.log"; fail "the job after the stop failed"; }
summary="$(grep 'finished:' "$work/submit-after-stop.log" || true)"
grep -q ', 0 lost' <<<"$summary" || { cat "$work/submit-after-stop.log"; fail "the job after the stop lost a worker"; }
for ((f = 0; f < frames; f++)); do
    name=$(printf 'frame_%04d.png' "$f")
    cmp -s "$work/out-after-stop/$name" "$work/reference/$name" || fail "after the stop: $name differs"
done
say "  $summary"
say "  with 2 workers: $frames frames byte-identical to paravol render"

say "all checks passed in $(elapsed) s"

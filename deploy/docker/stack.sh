#!/usr/bin/env bash
# Tests the swarm stack (deploy/docker/stack.yaml) end to end: builds the
# images (deploy/docker/build.sh), makes the certificates
# (deploy/docker/pki.sh; they reach the tasks as swarm secrets, the host's
# CLI uses the user certificate), makes this host a single-node swarm if it
# is in none, deploys the stack, waits until the coordinator and the three
# workers are healthy (`paravol health`, the images' HEALTHCHECK) and
# registered, submits the smoke job (deploy/docker/smoke-job.toml) with
# `paravol submit`, checks that every frame arrives and is byte-identical to
# a single-process `paravol render`, then removes the stack and, if this
# script created the swarm, leaves it. Clean-up runs on exit, on failure and
# on Ctrl-C; the exit status is non-zero on any failure.
#
#   deploy/docker/stack.sh [--no-build] [--binary PATH] [--keep-logs DIR]
#
#   --no-build       reuse the images from an earlier deploy/docker/build.sh
#   --binary PATH    build the images from this binary (e.g. target/debug/paravol)
#                    instead of a release build; also the host's CLI
#   --keep-logs DIR  write each service's log to DIR before clean-up
#
# Environment: PARAVOL_STACK_TIMEOUT (seconds to wait for the services and
# for the job, default 120), PARAVOL_PUBLISH (the coordinator's published
# port, default a free one).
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
        *) echo "stack.sh: unknown argument '$1'" >&2; exit 2 ;;
    esac
    shift
done

timeout_s="${PARAVOL_STACK_TIMEOUT:-120}"
started=$(date +%s.%N)
elapsed() { awk -v a="$started" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }
say() { echo "stack [$(elapsed) s] $*"; }
fail() { say "FAIL: $*"; exit 1; }

command -v docker >/dev/null || fail "docker is not installed"
docker info >/dev/null 2>&1 || fail "the Docker daemon does not answer"

stack="pvstack$$"
if [ -z "${PARAVOL_PUBLISH:-}" ]; then
    PARAVOL_PUBLISH=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])' 2>/dev/null || echo 17700)
fi
export PARAVOL_PUBLISH
url="https://127.0.0.1:$PARAVOL_PUBLISH"
work="$(mktemp -d "${TMPDIR:-/tmp}/paravol-stack.XXXXXX")"
created_swarm=0
deployed=0

cleanup() {
    local rc=$?
    set +e
    trap - INT TERM
    if [ "$deployed" = 1 ]; then
        if [ "$rc" != 0 ] || [ -n "$keep_logs" ]; then
            local dir="${keep_logs:-$work/logs}"
            mkdir -p "$dir"
            for s in coordinator worker; do
                docker service logs --raw "${stack}_$s" >"$dir/$s.log" 2>&1
            done
            if [ "$rc" != 0 ]; then
                docker service ps --no-trunc "${stack}_coordinator" "${stack}_worker" 2>&1 | sed 's/^/    /'
                for s in coordinator worker; do
                    echo "---- last lines of $s"
                    tail -n 20 "$dir/$s.log"
                done
                [ -n "$keep_logs" ] || echo "(logs kept in $dir)"
            fi
        fi
        docker stack rm "$stack" >/dev/null 2>&1
        # The stack's containers, network and volume go before the swarm.
        for _ in $(seq 1 60); do
            [ -z "$(docker ps -aq --filter "label=com.docker.stack.namespace=$stack")" ] \
                && ! docker network inspect "${stack}_cluster" >/dev/null 2>&1 && break
            sleep 0.5
        done
        docker volume rm "${stack}_coordinator-state" >/dev/null 2>&1
    fi
    if [ "$created_swarm" = 1 ]; then
        docker swarm leave --force >/dev/null 2>&1 && say "left the swarm this script created"
    fi
    # A failure keeps the work directory (its logs) for a look.
    [ "$rc" = 0 ] && rm -rf "$work"
    if [ "$rc" = 0 ]; then
        say "PASS (stack removed)"
    else
        say "FAILED with status $rc (stack removed)"
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

if [ "$build" = 1 ]; then
    say "building the images${binary:+ from $binary}"
    "$here/build.sh" ${binary:+--binary "$binary"} >"$work/build.log" 2>&1 || { tail -n 30 "$work/build.log"; fail "build.sh failed"; }
fi
paravol="${binary:-$repo/target/release/paravol}"
[ -x "$paravol" ] || fail "no host binary at $paravol"
export PARAVOL_PKI="$work/pki"
"$here/pki.sh" "$PARAVOL_PKI" --name coordinator --paravol "$paravol" 2>/dev/null || fail "pki.sh failed"
export PARAVOL_CA="$PARAVOL_PKI/user/ca.pem" PARAVOL_CERT="$PARAVOL_PKI/user/user.pem" \
    PARAVOL_KEY="$PARAVOL_PKI/user/user.key"
for image in "paravol-coordinator:${PARAVOL_TAG:-latest}" "paravol-worker:${PARAVOL_TAG:-latest}"; do
    docker image inspect "$image" >/dev/null 2>&1 || fail "image $image is missing (run build.sh)"
done

case "$(docker info --format '{{.Swarm.LocalNodeState}}')" in
    active) say "using the swarm this host is in" ;;
    inactive)
        say "docker swarm init (single node)"
        docker swarm init --advertise-addr 127.0.0.1 >"$work/swarm.log" 2>&1 \
            || { cat "$work/swarm.log"; fail "docker swarm init failed"; }
        created_swarm=1
        ;;
    *) fail "this host's swarm state is $(docker info --format '{{.Swarm.LocalNodeState}}')" ;;
esac

say "docker stack deploy $stack (coordinator on $url)"
deployed=1
docker stack deploy -c "$here/stack.yaml" "$stack" >"$work/deploy.log" 2>&1 \
    || { cat "$work/deploy.log"; fail "docker stack deploy failed"; }

# Healthy: the coordinator answers SERVING through the published port, and
# every worker task's own HEALTHCHECK (paravol health inside it) says
# healthy, which a worker is only once registered.
deadline=$(( $(date +%s) + timeout_s ))
until "$paravol" health "$url" --timeout 1 >/dev/null 2>&1; do
    [ "$(date +%s)" -lt "$deadline" ] || fail "the coordinator never turned SERVING at $url"
    sleep 1
done
say "coordinator: $("$paravol" health "$url")"
while :; do
    healthy=$(docker ps --filter "label=com.docker.swarm.service.name=${stack}_worker" \
        --filter health=healthy -q | wc -l)
    [ "$healthy" -ge 3 ] && break
    [ "$(date +%s)" -lt "$deadline" ] || fail "only $healthy of 3 worker tasks turned healthy within $timeout_s s"
    sleep 1
done
listing="$("$paravol" workers --coordinator "$url")"
n=$(grep -c ' ready ' <<<"$listing" || true)
[ "$n" -ge 3 ] || { echo "$listing"; fail "only $n of 3 workers are ready"; }
say "3 worker tasks healthy and registered:"
sed 's/^/    /' <<<"$listing"

# The job, and the reference: the same job in one process on the host.
job="$here/smoke-job.toml"
frames=$(sed -n 's/^frames *= *\([0-9]*\).*/\1/p' "$job")
sed -n '/^\[path\]/,$p' "$job" | sed '1d' >"$work/path.toml"
"$paravol" render --scene capsid --size 64 --image 128x128 --path "$work/path.toml" \
    --no-gif --out "$work/reference" >"$work/render.log" 2>&1 \
    || { cat "$work/render.log"; fail "paravol render failed"; }
say "submitting the smoke job"
if ! timeout "$timeout_s" "$paravol" submit "$job" --coordinator "$url" --out "$work/out" --json \
    >"$work/submit.json" 2>"$work/submit.log"; then
    cat "$work/submit.log" "$work/submit.json"
    fail "paravol submit failed or timed out"
fi
summary=$(cat "$work/submit.json")
grep -q '"state":"finished"' <<<"$summary" || fail "the job did not finish: $summary"
# The final event counts the members of an epoch that has ended (0), so
# the check is: no worker lost, and cells moved between the tasks.
grep -q '"worker_losses":0' <<<"$summary" || fail "a worker was lost during the job: $summary"
grep -q '"cells_fetched":0,' <<<"$summary" && fail "no cell moved between the worker tasks: $summary"
for ((f = 0; f < frames; f++)); do
    name=$(printf 'frame_%04d.png' "$f")
    [ -s "$work/out/$name" ] || fail "$name did not arrive"
    cmp -s "$work/out/$name" "$work/reference/$name" \
        || fail "$name differs from the single-process render"
done
[ -s "$work/out/animation.gif" ] || fail "animation.gif did not arrive"
say "  $frames frames and animation.gif arrived, byte-identical to paravol render"
say "all checks passed in $(elapsed) s"

#!/usr/bin/env bash
# The fault suite across containers (issue 10 §8). Each scenario starts a
# fresh cluster from the FROM-scratch images: a coordinator and 4 workers,
# all with mutual TLS (a cluster CA made here with `paravol cert`, workers
# joining with a join token), on two private Docker networks the script
# creates: `ctl` (coordinator and workers) and `peer` (workers only; the
# workers advertise their peer-network addresses for cells). It submits a
# small job, injects the fault mid-job and checks that
#
#   - the job finishes;
#   - every frame is byte-identical to `paravol render --job` on the host;
#   - the job store (the coordinator's SQLite, read with python3) has each
#     frame exactly once, with the sha256 of the reference frame;
#   - rogue attempts are refused and counted;
#
# and prints the time to detect. Scenarios (all by default, in this order):
#
#   kill9      kill -9 of a worker mid-job (detect: the coordinator drops it)
#   sigstop    SIGSTOP of a worker for 10 s, then SIGCONT; its late tiles are
#              refused (paravol_tiles_refused_total)
#   asym       asymmetric partition: a worker cut off the peer network but
#              not from the coordinator (detect: the partition verdict)
#   partition  full partition of a worker (both networks)
#   coordinator  20 kill -9s of the coordinator at random points of one job,
#              each followed by a restart (detect: until every worker is
#              registered again)
#   rolling    rolling restart of every worker (docker stop: SIGTERM drains)
#              (detect: SIGTERM to exit)
#   rogue      a container without a certificate tries to register, renew a
#              lease, send tiles, leave as another worker, join with a
#              guessed token and send peer messages (examples/rogue.rs);
#              all refused and counted (detect: the probe's run time)
#
#   deploy/docker/faults.sh [--runs N] [--no-build] [--binary PATH]
#                           [--keep-logs DIR] [SCENARIO...]
#
#   --runs N         run the scenarios N times (default 1); a summary table
#                    gives passes and the detection median and maximum
#   --no-build       reuse the images (paravol-*:faults) of an earlier run
#   --binary PATH    the paravol binary for the images and the host
#                    (default target/debug/paravol; built if missing)
#   --keep-logs DIR  keep every container's log of every scenario in DIR
#
# Everything the script creates (containers, networks, files) is removed on
# exit, also on failure and Ctrl-C. Exit status: 0 when every scenario of
# every run passed.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
runs=1
build=1
binary=""
keep_logs=""
all=(kill9 sigstop asym partition coordinator rolling rogue)
chosen=()
while [ $# -gt 0 ]; do
    case "$1" in
        --runs) runs="${2:?--runs needs a number}"; shift ;;
        --no-build) build=0 ;;
        --binary) binary="${2:?--binary needs a path}"; shift ;;
        --keep-logs) keep_logs="${2:?--keep-logs needs a directory}"; shift ;;
        -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "${BASH_SOURCE[0]}"; exit 0 ;;
        -*) echo "faults.sh: unknown option '$1'" >&2; exit 2 ;;
        *)
            case " ${all[*]} " in
                *" $1 "*) chosen+=("$1") ;;
                *) echo "faults.sh: unknown scenario '$1' (one of: ${all[*]})" >&2; exit 2 ;;
            esac ;;
    esac
    shift
done
[ ${#chosen[@]} -gt 0 ] || chosen=("${all[@]}")

started=$(date +%s.%N)
elapsed() { awk -v a="$started" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }
say() { echo "faults [$(elapsed) s] $*"; }
fail() { say "FAIL: $*"; exit 1; }
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(date +%s.%N)" 'BEGIN { printf "%.2f", b - a }'; }

command -v docker >/dev/null || fail "docker is not installed"
docker info >/dev/null 2>&1 || fail "the Docker daemon does not answer"
command -v python3 >/dev/null || fail "python3 is needed (it reads the job store)"

prefix="pvf$$"
tag=faults
n=$(( $$ % 200 + 20 ))
ctl_net="$prefix-ctl"; ctl="172.29.$n"
peer_net="$prefix-peer"; peer="172.28.$n"
coord_ip="$ctl.10"
work="$(mktemp -d "${TMPDIR:-/tmp}/paravol-faults.XXXXXX")"
results="$work/results"
: >"$results"

cleanup() {
    local rc=$?
    set +e
    trap - INT TERM
    local ids
    ids=$(docker ps -aq --filter "name=^$prefix-")
    [ -z "$ids" ] || docker rm -f $ids >/dev/null 2>&1
    docker network rm "$ctl_net" "$peer_net" >/dev/null 2>&1
    rm -rf "$work"
    if [ "$rc" = 0 ]; then say "PASS (cleaned up)"; else say "FAILED with status $rc (cleaned up)"; fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# ---------------------------------------------------------------- images
binary="${binary:-$repo/target/debug/paravol}"
rogue_bin="$repo/target/debug/examples/rogue"
if [ "$build" = 1 ]; then
    if [ ! -x "$binary" ] || [ ! -x "$rogue_bin" ]; then
        say "cargo build --bin paravol --example rogue"
        (cd "$repo" && cargo build --bin paravol --example rogue) >"$work/cargo.log" 2>&1 \
            || { tail -n 30 "$work/cargo.log"; fail "cargo build failed"; }
    fi
    say "building the images (tag $tag) from $binary"
    PARAVOL_DOCKER_CONTEXT="$work/context" "$here/build.sh" --binary "$binary" \
        --probe "$rogue_bin" --tag "$tag" >"$work/build.log" 2>&1 \
        || { cat "$work/build.log"; fail "build.sh failed"; }
    rm -rf "$work/context"
fi
for image in paravol-coordinator paravol-worker paravol-probe; do
    docker image inspect "$image:$tag" >/dev/null 2>&1 || fail "image $image:$tag is missing (run without --no-build)"
done
paravol="$binary"
[ -x "$paravol" ] || fail "no host binary at $paravol"

# ---------------------------------------------------------------- PKI
# The CA and certificates, made on the host with `paravol cert`; each
# container mounts only what its role needs (keys readable by uid 65534,
# the images' user).
pki="$work/pki"
"$paravol" cert init --dir "$pki" >/dev/null
"$paravol" cert issue --ca "$pki" --name coordinator --role coordinator \
    --san "$coord_ip" --san 127.0.0.1 --out "$pki" >/dev/null
"$paravol" cert issue --ca "$pki" --name faults --role user --out "$pki" >/dev/null
python3 -c 'import secrets; print(secrets.token_hex(24))' >"$pki/join_token"
python3 -c 'import secrets; print(secrets.token_hex(24))' >"$pki/read_token"
mkdir -p "$work/pki-coordinator" "$work/pki-worker" "$work/pki-rogue"
cp "$pki"/{ca.pem,ca.key,coordinator.pem,coordinator.key,join_token,read_token} "$work/pki-coordinator/"
cp "$pki"/{ca.pem,join_token} "$work/pki-worker/"
cp "$pki/ca.pem" "$work/pki-rogue/"
chown -R 65534:65534 "$work/pki-coordinator" "$work/pki-worker" "$work/pki-rogue"
chmod 0500 "$work/pki-coordinator" "$work/pki-worker" "$work/pki-rogue"
export PARAVOL_COORDINATOR="https://$coord_ip:7700"
export PARAVOL_CA="$pki/ca.pem" PARAVOL_CERT="$pki/faults.pem" PARAVOL_KEY="$pki/faults.key"
read_token="$(cat "$pki/read_token")"

# ---------------------------------------------------------------- networks
docker network create --driver bridge --subnet "$ctl.0/24" "$ctl_net" >/dev/null
docker network create --driver bridge --internal --subnet "$peer.0/24" "$peer_net" >/dev/null
say "networks $ctl_net ($ctl.0/24) and $peer_net ($peer.0/24, internal)"

# ---------------------------------------------------------------- the job
job="$work/job.toml"
write_job() { # FRAMES NAME [IMAGE_SIDE, default 128]
    cat >"$job" <<EOF
name = "faults: $2"
[dataset]
scene = "capsid"
size = 128
[image]
width = ${3:-128}
height = ${3:-128}
[path]
kind = "orbit"
axis = "y"
start_deg = 0.0
step_deg = 1.0
frames = $1
distance = 2.5
elevation_deg = 20.0
[execution]
algorithm = "rayfront"
transport = "grpc"
tile_size = 8
cell_size = 16
frames_per_phase = 1
EOF
}
reference() { # FRAMES [IMAGE_SIDE] -> $work/ref-FRAMES-IMAGE_SIDE
    local out="$work/ref-$1-${2:-128}"
    [ -d "$out" ] && return 0
    write_job "$1" reference "${2:-128}"
    "$paravol" render --job "$job" --no-gif --out "$out" >"$work/render.log" 2>&1 \
        || { cat "$work/render.log"; fail "paravol render failed"; }
}

# ---------------------------------------------------------------- cluster
W=4
state=""
coordinator() {
    docker run -d --name "$prefix-coord" --network "$ctl_net" --ip "$coord_ip" \
        -v "$work/pki-coordinator:/pki:ro" -v "$state:/var/lib/paravol" \
        -e PARAVOL_CA_FILE=/pki/ca.pem -e PARAVOL_CERT_FILE=/pki/coordinator.pem \
        -e PARAVOL_KEY_FILE=/pki/coordinator.key -e PARAVOL_CA_KEY_FILE=/pki/ca.key \
        -e PARAVOL_JOIN_TOKEN_FILE=/pki/join_token -e PARAVOL_READ_TOKEN_FILE=/pki/read_token \
        -e PARAVOL_LISTEN_HTTP=0.0.0.0:7780 -e PARAVOL_CA=/pki/ca.pem \
        -e PARAVOL_LEASE_MS=3000 -e PARAVOL_PROGRESS_TIMEOUT_MS=20000 \
        -e PARAVOL_LOG=info -e NO_COLOR=1 \
        "paravol-coordinator:$tag" >/dev/null
}
worker() { # I
    local i=$1 name="$prefix-w$1"
    docker create --name "$name" --hostname "w$i" --network "$ctl_net" --ip "$ctl.1$i" \
        -v "$work/pki-worker:/pki:ro" \
        -e PARAVOL_COORDINATOR="https://$coord_ip:7700" -e PARAVOL_CA_FILE=/pki/ca.pem \
        -e PARAVOL_JOIN_TOKEN_FILE=/pki/join_token -e PARAVOL_NAME="w$i" \
        -e PARAVOL_ADVERTISE_GRPC="$peer.1$i:7701" -e PARAVOL_ADVERTISE_QUIC="$peer.1$i:7702" \
        -e PARAVOL_HEARTBEAT_MS=500 -e PARAVOL_THREADS=1 -e PARAVOL_DRAIN_TIMEOUT_MS=20000 \
        -e PARAVOL_HEALTH_ADDR="w$i:7701" -e PARAVOL_CA=/pki/ca.pem \
        -e PARAVOL_CERT=/var/lib/paravol-worker/paravol-worker-state/worker.pem \
        -e PARAVOL_KEY=/var/lib/paravol-worker/paravol-worker-state/worker.key \
        -e PARAVOL_LOG=info -e NO_COLOR=1 \
        "paravol-worker:$tag" >/dev/null
    docker network connect --ip "$peer.1$i" "$peer_net" "$name"
    docker start "$name" >/dev/null
}
ready_workers() {
    "$paravol" workers 2>/dev/null | grep -c ' ready ' || true
}
wait_ready() { # N TIMEOUT_S
    local deadline=$(( $(date +%s) + $2 ))
    until [ "$(ready_workers)" -ge "$1" ]; do
        [ "$(date +%s)" -lt "$deadline" ] || return 1
        sleep 0.2
    done
}
start_cluster() { # SCENARIO
    state="$work/state-$1-$run"
    mkdir -p "$state" && chown 65534:65534 "$state"
    coordinator
    for i in $(seq 1 $W); do worker "$i"; done
    wait_ready $W 60 || fail "only $(ready_workers) of $W workers registered"
}
save_logs() { # SCENARIO
    [ -n "$keep_logs" ] || return 0
    local dir="$keep_logs/run$run-$1"
    mkdir -p "$dir"
    for c in $(docker ps -a --format '{{.Names}}' --filter "name=^$prefix-"); do
        docker logs "$c" >"$dir/${c#"$prefix"-}.log" 2>&1
    done
}
stop_cluster() {
    local ids
    ids=$(docker ps -aq --filter "name=^$prefix-")
    [ -z "$ids" ] || docker rm -f $ids >/dev/null 2>&1 || true
}

# ---------------------------------------------------------------- job checks
sql() { # QUERY
    python3 - "$state/jobs.sqlite" "$1" <<'EOF'
import sqlite3, sys
con = sqlite3.connect(f"file:{sys.argv[1]}?mode=ro", uri=True, timeout=10)
for row in con.execute(sys.argv[2]):
    print("|".join(str(c) for c in row))
EOF
}
submit() { # FRAMES NAME [IMAGE_SIDE] -> job id
    write_job "$1" "$2" "${3:-128}"
    "$paravol" submit "$job" --detach --json 2>"$work/submit.err" \
        | python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])' \
        || { cat "$work/submit.err"; fail "paravol submit failed"; }
}
frames_done() { sql "SELECT COUNT(*) FROM frames WHERE job_id = $1" 2>/dev/null || echo 0; }
job_state() { sql "SELECT state FROM jobs WHERE id = $1" 2>/dev/null || echo unknown; }
wait_frames() { # JOB N TIMEOUT_S
    local deadline=$(( $(date +%s) + $3 ))
    until [ "$(frames_done "$1")" -ge "$2" ]; do
        [ "$(date +%s)" -lt "$deadline" ] || fail "job $1 did not reach $2 frames in $3 s ($(frames_done "$1"))"
        sleep 0.1
    done
}
wait_finished() { # JOB TIMEOUT_S
    local deadline=$(( $(date +%s) + $2 )) s
    while :; do
        s=$(job_state "$1")
        case "$s" in
            finished) return 0 ;;
            failed|cancelled) fail "job $1 $s: $(sql "SELECT error FROM jobs WHERE id = $1")" ;;
        esac
        [ "$(date +%s)" -lt "$deadline" ] || fail "job $1 still $s after $2 s ($(frames_done "$1") frames)"
        sleep 0.2
    done
}
verify() { # JOB FRAMES [IMAGE_SIDE]
    local jobid=$1 frames=$2 side=${3:-128} out
    reference "$frames" "$side"
    out=$(python3 - "$state" "$jobid" "$frames" "$work/ref-$frames-$side" <<'PY'
import hashlib, os, sqlite3, sys
state, job, frames, ref = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
con = sqlite3.connect(f"file:{state}/jobs.sqlite?mode=ro", uri=True, timeout=10)
rows = con.execute("SELECT frame, path, sha256 FROM frames WHERE job_id = ?", (job,)).fetchall()
dups = con.execute("SELECT COUNT(*) FROM (SELECT frame FROM frames WHERE job_id = ? GROUP BY frame HAVING COUNT(*) > 1)", (job,)).fetchone()[0]
bad = []
if len(rows) != frames:
    bad.append(f"{len(rows)} frame rows, not {frames}")
if dups:
    bad.append(f"{dups} duplicated frame rows")
if sorted(r[0] for r in rows) != list(range(frames)):
    bad.append("the rows are not frames 0..n-1 once each")
for frame, path, sha in rows:
    name = f"frame_{frame:04d}.png"
    want = open(os.path.join(ref, name), "rb").read()
    local = os.path.join(state, os.path.relpath(path, "/var/lib/paravol"))
    got = open(local, "rb").read() if os.path.exists(local) else None
    if got != want:
        bad.append(f"{name} differs from paravol render" if got else f"{name} is missing")
    if sha != hashlib.sha256(want).hexdigest():
        bad.append(f"the row of {name} has another sha256 than the reference")
if bad:
    print("; ".join(bad[:5]))
    sys.exit(1)
print(f"{frames} frames byte-identical to paravol render; {len(rows)} rows, none duplicated")
PY
) || fail "job $jobid: $out"
    say "  $out"
}
# The seconds from $1 (a Unix time) to the first coordinator log line after
# it matching the extended regex $2; waits at most $3 s.
detect() { # SINCE REGEX TIMEOUT_S
    local deadline=$(( $(date +%s) + $3 )) line
    while :; do
        line=$(docker logs -t --since "$1" "$prefix-coord" 2>&1 | grep -m1 -E "$2" || true)
        if [ -n "$line" ]; then
            python3 - "$1" "${line%% *}" <<'EOF'
import sys, datetime
t0 = float(sys.argv[1])
ts = sys.argv[2].rstrip("Z")
whole, _, frac = ts.partition(".")
t = datetime.datetime.strptime(whole, "%Y-%m-%dT%H:%M:%S").replace(tzinfo=datetime.timezone.utc).timestamp()
t += float("0." + (frac or "0"))
print(f"{t - t0:.2f}")
EOF
            return 0
        fi
        [ "$(date +%s)" -lt "$deadline" ] || { echo "none"; return 0; }
        sleep 0.1
    done
}
metric() { # NAME_REGEX -> sum of matching samples
    curl -sf -H "Authorization: Bearer $read_token" "http://$coord_ip:7780/metrics" \
        | awk -v re="$1" '$0 !~ /^#/ && $1 ~ re { s += $2 } END { printf "%d", s }'
}
record() { # SCENARIO DETECT
    echo "$1 $run pass $2" >>"$results"
}

# ---------------------------------------------------------------- scenarios
LOST='worker lost|partition: dropping|progress watchdog drops'

scenario_kill9() {
    local frames=$FRAMES jobid t0 d
    jobid=$(submit $frames kill9)
    wait_frames "$jobid" 2 60
    t0=$(now)
    docker kill -s KILL "$prefix-w2" >/dev/null
    d=$(detect "$t0" "$LOST" 15)
    say "  kill -9 w2: detected in $d s"
    [ "$d" != none ] || fail "the coordinator never dropped the killed worker"
    wait_finished "$jobid" 120
    verify "$jobid" $frames
    record kill9 "$d"
}

scenario_sigstop() {
    local frames=$FRAMES jobid t0 d before after
    jobid=$(submit $frames sigstop)
    wait_frames "$jobid" 2 60
    before=$(metric '^paravol_tiles_refused_total')
    t0=$(now)
    docker kill -s STOP "$prefix-w3" >/dev/null
    d=$(detect "$t0" "$LOST" 10)
    sleep "$(awk -v a="$t0" -v b="$(now)" 'BEGIN { s = 10 - (b - a); print (s > 0 ? s : 0) }')"
    docker kill -s CONT "$prefix-w3" >/dev/null
    say "  SIGSTOP w3 for 10 s: detected in $d s"
    [ "$d" != none ] || fail "the coordinator never dropped the stopped worker"
    wait_finished "$jobid" 120
    sleep 1
    after=$(metric '^paravol_tiles_refused_total')
    local registered
    registered=$(docker logs "$prefix-w3" 2>&1 | grep -c ' registered worker=' || true)
    say "  after SIGCONT: $((after - before)) tiles refused since the stop (paravol_tiles_refused_total: stale epoch or registration); w3 registered $registered times"
    [ "$registered" -ge 2 ] || fail "the resumed worker kept its lapsed registration (it registered $registered times)"
    verify "$jobid" $frames
    record sigstop "$d"
}

scenario_asym() {
    local frames=$FRAMES jobid t0 d
    jobid=$(submit $frames asym)
    wait_frames "$jobid" 2 60
    t0=$(now)
    docker network disconnect -f "$peer_net" "$prefix-w4"
    d=$(detect "$t0" 'partition: dropping|progress watchdog drops' 25)
    say "  w4 cut off the peer network (still reaches the coordinator): detected in $d s"
    [ "$d" != none ] || fail "the partition was never detected"
    docker logs "$prefix-coord" 2>&1 | grep -E 'partition: dropping' | tail -n 1 | sed 's/^/    /'
    wait_finished "$jobid" 120
    verify "$jobid" $frames
    record asym "$d"
}

scenario_partition() {
    local frames=$FRAMES jobid t0 d
    jobid=$(submit $frames partition)
    wait_frames "$jobid" 2 60
    t0=$(now)
    docker network disconnect -f "$peer_net" "$prefix-w1"
    docker network disconnect -f "$ctl_net" "$prefix-w1"
    d=$(detect "$t0" "$LOST" 15)
    say "  w1 cut off both networks: detected in $d s"
    [ "$d" != none ] || fail "the partition was never detected"
    wait_finished "$jobid" 120
    # Healed: the worker comes back and registers again (a new id).
    docker network connect --ip "$ctl.11" "$ctl_net" "$prefix-w1"
    docker network connect --ip "$peer.11" "$peer_net" "$prefix-w1"
    verify "$jobid" $frames
    wait_ready $W 30 || fail "the healed worker did not register again"
    say "  healed: w1 registered again"
    record partition "$d"
}

scenario_coordinator() {
    local frames=$COORD_FRAMES jobid kills=0 t0 d worst=0 list=()
    jobid=$(submit $frames coordinator $COORD_SIDE)
    wait_frames "$jobid" 1 60
    while [ $kills -lt 20 ] && [ "$(job_state "$jobid")" != finished ]; do
        # A random point of the job: 0 to 0.8 s after every worker is back.
        sleep "$(python3 -c 'import random; print(round(random.uniform(0.0, 0.8), 2))')"
        docker kill -s KILL "$prefix-coord" >/dev/null
        kills=$((kills + 1))
        docker start "$prefix-coord" >/dev/null
        t0=$(now)
        wait_ready $W 30 || fail "after kill $kills the workers did not register again"
        d=$(since "$t0")
        list+=("$d")
    done
    d=$(printf '%s\n' "${list[@]}" | sort -n | awk '{ a[NR] = $1 } END { print a[int((NR + 1) / 2)] }')
    worst=$(printf '%s\n' "${list[@]}" | sort -n | tail -n 1)
    say "  $kills kill -9s of the coordinator, each restarted; workers back in median $d s, max $worst s"
    [ $kills -ge 20 ] || say "  (the job finished after $kills kills)"
    wait_finished "$jobid" 180
    verify "$jobid" $frames $COORD_SIDE
    for x in "${list[@]}"; do record coordinator "$x"; done
}

scenario_rolling() {
    local frames=$FRAMES jobid t0 d list=() i code
    jobid=$(submit $frames rolling)
    wait_frames "$jobid" 2 60
    for i in $(seq 1 $W); do
        t0=$(now)
        docker stop -t 40 "$prefix-w$i" >/dev/null
        d=$(since "$t0")
        code=$(docker inspect --format '{{.State.ExitCode}}' "$prefix-w$i")
        [ "$code" = 0 ] || fail "w$i exited with $code after docker stop"
        # grep -c, not -q: -q exits at the first match, docker logs then
        # dies of SIGPIPE and pipefail fails the check (seen once in 5 runs).
        docker logs "$prefix-w$i" 2>&1 | grep -cE 'drained: the coordinator released|draining: no epoch runs|draining: released at once' >/dev/null \
            || { docker logs "$prefix-w$i" 2>&1 | tail -n 5; fail "w$i did not drain"; }
        list+=("$d")
        docker start "$prefix-w$i" >/dev/null
        wait_ready $W 30 || fail "w$i did not register again"
    done
    say "  rolling restart of w1..w$W: drains took ${list[*]} s"
    wait_finished "$jobid" 120
    verify "$jobid" $frames
    for x in "${list[@]}"; do record rolling "$x"; done
}

scenario_rogue() {
    local frames=$FRAMES jobid t0 d before after out
    jobid=$(submit $frames rogue)
    wait_frames "$jobid" 1 60
    before=$(docker logs "$prefix-coord" 2>&1 | grep -c 'refused' || true)
    docker create --name "$prefix-rogue" --network "$ctl_net" -v "$work/pki-rogue:/pki:ro" \
        "paravol-probe:$tag" --coordinator "https://$coord_ip:7700" --ca /pki/ca.pem \
        --worker "$peer.12:7701" >/dev/null
    docker network connect "$peer_net" "$prefix-rogue"
    t0=$(now)
    docker start -a "$prefix-rogue" >"$work/rogue.out" 2>&1 || true
    d=$(since "$t0")
    sed 's/^/    /' "$work/rogue.out"
    code=$(docker inspect --format '{{.State.ExitCode}}' "$prefix-rogue")
    [ "$code" = 0 ] || fail "the rogue got $code attempts through"
    grep -q 'rogue: 0 attempts accepted' "$work/rogue.out" || fail "the probe did not finish"
    sleep 0.5
    after=$(docker logs "$prefix-coord" 2>&1 | grep -c 'refused' || true)
    out=$(docker logs "$prefix-coord" 2>&1 | grep 'refused' | grep -c 'unauthenticated client' || true)
    say "  every rogue attempt refused in $d s; the coordinator logged $((after - before)) refusals ($out of an unauthenticated client)"
    [ $((after - before)) -ge 4 ] || fail "the coordinator counted $((after - before)) refusals, expected at least 4"
    wait_finished "$jobid" 120
    verify "$jobid" $frames
    record rogue "$d"
}

# ---------------------------------------------------------------- runs
# Jobs long enough that a fault hits mid-job on a quiet machine too: 96
# frames took 2.5 s on 4 idle workers, so the asymmetric cut (detected in
# about 3 s) came after the last tile; 360 frames (a full turn) take about
# 10 s there and longer under load.
FRAMES=360
# The coordinator scenario wants 20 kills inside one job: each costs about
# 1-2 s (restart, every worker back, 0-0.8 s of work), and 240 frames
# outran 20 kills in most runs (1-10 kills); 1440 gave 20 kills in 176 s at
# load 15, 720 only 8 kills at load 3: five turns at 1 degree. On
# 2026-12-21 the 20 kills took 68 s, then the 1800 frames at 128^2 took
# 162 s more, about what the whole job takes at the 11 frames/s of the
# 360-frame scenarios: little of it is rendered between kills. So its
# frames are 64^2, a quarter of the pixels after the kills and in its
# reference; the next run had 20 kills in 65 s and the scenario took 104 s
# (229 s before).
COORD_FRAMES=1800
COORD_SIDE=64
say "rendering the references on the host (paravol render --job)"
reference $FRAMES
reference $COORD_FRAMES $COORD_SIDE
failures=0
for run in $(seq 1 "$runs"); do
    for s in "${chosen[@]}"; do
        say "run $run/$runs: $s"
        t_s=$(now)
        if ( set -e; start_cluster "$s"; "scenario_$s" ); then
            say "  $s passed in $(since "$t_s") s"
        else
            failures=$((failures + 1))
            echo "$s $run fail -" >>"$results"
            say "  $s FAILED (run $run)"
            keep_logs="${keep_logs:-$work/failed-logs}"
            save_logs "$s"
            for c in coord w1 w2 w3 w4; do
                echo "---- last lines of $c"
                docker logs "$prefix-$c" 2>&1 | tail -n 8
            done
        fi
        save_logs "$s"
        stop_cluster
    done
done

# ---------------------------------------------------------------- summary
python3 - "$results" "$runs" "${chosen[@]}" <<'EOF'
import statistics, sys
path, runs, names = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
rows = [l.split() for l in open(path) if l.strip()]
print(f"{'scenario':<12} {'passes':>7} {'detect median s':>16} {'detect max s':>13}  detect is")
what = {
    "kill9": "kill -> coordinator drops it",
    "sigstop": "SIGSTOP -> coordinator drops it",
    "asym": "cut -> partition verdict",
    "partition": "cut -> coordinator drops it",
    "coordinator": "restart -> all workers back",
    "rolling": "SIGTERM -> drained and exited",
    "rogue": "probe start -> all refused",
}
for n in names:
    runs_of = {}
    for r in rows:
        if r[0] == n:
            runs_of.setdefault(r[1], []).append(r)
    passes = sum(1 for rs in runs_of.values() if all(x[2] != "fail" for x in rs))
    times = [float(x[3]) for rs in runs_of.values() for x in rs if x[2] == "pass" and x[3] not in ("-", "none")]
    med = f"{statistics.median(times):.2f}" if times else "-"
    mx = f"{max(times):.2f}" if times else "-"
    print(f"{n:<12} {passes:>4}/{runs:<2} {med:>16} {mx:>13}  {what.get(n, '')}")
EOF
[ "$failures" = 0 ] || fail "$failures scenario runs failed"
say "all scenarios passed ($runs run(s))"

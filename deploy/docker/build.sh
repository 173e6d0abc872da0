#!/usr/bin/env bash
# Builds the paravol container images without pulling anything: the release
# binary from this checkout, the shared libraries `ldd` lists for it and the
# dynamic loader are copied into a build context, and deploy/docker/Dockerfile
# builds three images FROM scratch from it:
#
#   paravol              the binary (any subcommand; CLI use)
#   paravol-coordinator  `paravol coordinator`
#   paravol-worker       `paravol worker`
#
#   paravol-probe        the binary plus `rogue` (examples/rogue.rs), a hostile
#                        client without a certificate (only with --probe)
#
#   deploy/docker/build.sh [--no-cargo] [--binary PATH] [--probe PATH] [--tag TAG]
#
#   --no-cargo     use the existing target/release/paravol instead of running
#                  `cargo build --release` first
#   --binary PATH  put this paravol binary in the images (e.g. the optimised
#                  dev build target/debug/paravol); implies --no-cargo
#   --probe PATH   also build paravol-probe with this `rogue` binary
#                  (cargo build --example rogue)
#   --tag TAG      image tag (default: latest)
#
# The context goes to target/docker-context (PARAVOL_DOCKER_CONTEXT
# overrides it).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
context="${PARAVOL_DOCKER_CONTEXT:-$repo/target/docker-context}"
cargo=1
tag=latest
binary=""
probe=""

while [ $# -gt 0 ]; do
    case "$1" in
        --no-cargo) cargo=0 ;;
        --binary) binary="${2:?--binary needs a path}"; cargo=0; shift ;;
        --probe) probe="${2:?--probe needs a path}"; shift ;;
        --tag) tag="${2:?--tag needs a value}"; shift ;;
        -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "${BASH_SOURCE[0]}"; exit 0 ;;
        *) echo "build.sh: unknown argument '$1'" >&2; exit 2 ;;
    esac
    shift
done

log() { echo "build.sh: $*" >&2; }

if [ "$cargo" = 1 ]; then
    log "cargo build --release"
    (cd "$repo" && cargo build --release --bin paravol)
fi
binary="${binary:-$repo/target/release/paravol}"
[ -x "$binary" ] || { log "no binary at $binary"; exit 1; }
[ -z "$probe" ] || [ -x "$probe" ] || { log "no probe binary at $probe"; exit 1; }

# A fresh context: rootfs/ (owned by root in the image) and state/ (owned by
# the unprivileged user).
rm -rf "$context"
mkdir -p "$context/rootfs/usr/local/bin" "$context/rootfs/etc" \
    "$context/state/tmp" "$context/state/var/lib/paravol" \
    "$context/state/var/lib/paravol-worker" "$context/rootfs/srv/paravol/data"
chmod 1777 "$context/state/tmp"

# The binary without its debug sections (line tables make it ~100 MB); the
# symbol table stays, so panics still name functions.
objcopy --strip-debug "$binary" "$context/rootfs/usr/local/bin/paravol"
chmod 0755 "$context/rootfs/usr/local/bin/paravol"
mkdir -p "$context/probe/usr/local/bin"
if [ -n "$probe" ]; then
    objcopy --strip-debug "$probe" "$context/probe/usr/local/bin/rogue"
    chmod 0755 "$context/probe/usr/local/bin/rogue"
fi

# Every library ldd resolves, and the loader, at the same absolute paths
# (symbolic links followed, so the image holds real files). linux-vdso has no
# file and is skipped.
libs=$(ldd "$binary" | awk '
    $2 == "=>" && $3 ~ /^\// { print $3; next }
    $1 ~ /^\// { print $1 }')
[ -n "$libs" ] || { log "ldd listed no libraries; is the binary static?"; }
for lib in $libs; do
    mkdir -p "$context/rootfs$(dirname "$lib")"
    cp -L "$lib" "$context/rootfs$lib"
    log "library $lib"
done
interp=$(readelf -l "$binary" | sed -n 's/.*Requesting program interpreter: \(.*\)\]/\1/p')
if [ -n "$interp" ] && [ ! -e "$context/rootfs$interp" ]; then
    mkdir -p "$context/rootfs$(dirname "$interp")"
    cp -L "$interp" "$context/rootfs$interp"
    log "loader $interp"
fi

# Host names (peers' advertised gRPC addresses, the coordinator URL) resolve
# through /etc/hosts and Docker's DNS; glibc's files and dns back ends are
# built into libc, so no libnss module is needed.
printf 'hosts: files dns\n' > "$context/rootfs/etc/nsswitch.conf"
cp "$here/Dockerfile" "$context/Dockerfile"

# The legacy builder needs no buildx plug-in and no network.
if ! docker buildx version >/dev/null 2>&1; then
    export DOCKER_BUILDKIT=0
fi
targets="paravol coordinator worker"
[ -z "$probe" ] || targets="$targets probe"
for target in $targets; do
    case "$target" in
        paravol) image="paravol:$tag" ;;
        *) image="paravol-$target:$tag" ;;
    esac
    log "docker build --target $target -t $image"
    docker build --quiet --target "$target" -t "$image" "$context" >/dev/null
done
docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E '^paravol(-worker|-coordinator|-probe)?:' >&2

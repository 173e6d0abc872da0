#!/usr/bin/env bash
# Makes the certificates and tokens a containerised cluster needs, with
# `paravol cert` on the host, in one directory per role (each container
# mounts, or gets as swarm secrets, only its own):
#
#   DIR/coordinator/  ca.pem ca.key coordinator.pem coordinator.key join_token read_token token
#   DIR/worker/       ca.pem join_token      (workers join with the token and keep
#                                              the certificate they get)
#   DIR/user/         ca.pem user.pem user.key token read_token   (the host's CLI)
#
#   deploy/docker/pki.sh DIR [--name COORDINATOR_NAME] [--san NAME_OR_IP]... [--paravol BIN]
#
#   --name    the coordinator's certificate name: the host name workers dial
#             it by (default "coordinator"; compose.yaml uses
#             <cluster>-coordinator)
#   --san     more names or addresses of the coordinator (127.0.0.1 is always
#             added: the published port and the health check)
#   --paravol the paravol binary (default: target/release/paravol, else
#             target/debug/paravol, else `paravol` on PATH)
#
# The coordinator's and the workers' files are given to uid 65534 (the
# images' user) with keys readable by it alone, so run it as root (or
# chown them yourself). DIR is created; existing files are replaced.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
dir=""
name=coordinator
sans=(--san 127.0.0.1)
paravol=""
while [ $# -gt 0 ]; do
    case "$1" in
        --name) name="${2:?--name needs a value}"; shift ;;
        --san) sans+=(--san "${2:?--san needs a value}"); shift ;;
        --paravol) paravol="${2:?--paravol needs a path}"; shift ;;
        -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "${BASH_SOURCE[0]}"; exit 0 ;;
        -*) echo "pki.sh: unknown option '$1'" >&2; exit 2 ;;
        *) dir="$1" ;;
    esac
    shift
done
[ -n "$dir" ] || { echo "usage: pki.sh DIR [--name NAME] [--san X]..." >&2; exit 2; }
if [ -z "$paravol" ]; then
    for p in "$repo/target/release/paravol" "$repo/target/debug/paravol" "$(command -v paravol || true)"; do
        [ -n "$p" ] && [ -x "$p" ] && { paravol="$p"; break; }
    done
fi
[ -x "$paravol" ] || { echo "pki.sh: no paravol binary (--paravol BIN)" >&2; exit 1; }

token() { python3 -c 'import secrets; print(secrets.token_hex(24))' 2>/dev/null || head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n'; }

ca="$dir/ca"
rm -rf "$dir"
mkdir -p "$ca" "$dir/coordinator" "$dir/worker" "$dir/user"
"$paravol" cert init --dir "$ca" >/dev/null
"$paravol" cert issue --ca "$ca" --name "$name" --role coordinator "${sans[@]}" --out "$ca" >/dev/null
"$paravol" cert issue --ca "$ca" --name user --role user --out "$ca" >/dev/null
token >"$ca/join_token"
token >"$ca/token"
token >"$ca/read_token"
cp "$ca/ca.pem" "$ca/ca.key" "$ca/join_token" "$ca/read_token" "$ca/token" "$dir/coordinator/"
cp "$ca/$name.pem" "$dir/coordinator/coordinator.pem"
cp "$ca/$name.key" "$dir/coordinator/coordinator.key"
cp "$ca/ca.pem" "$ca/join_token" "$dir/worker/"
cp "$ca/ca.pem" "$ca/user.pem" "$ca/user.key" "$ca/token" "$ca/read_token" "$dir/user/"
chmod 0600 "$dir"/coordinator/* "$dir"/worker/* "$dir/user/user.key"
chmod 0644 "$dir/coordinator/ca.pem" "$dir/coordinator/coordinator.pem" "$dir/worker/ca.pem"
if [ "$(id -u)" = 0 ]; then
    chown -R 65534:65534 "$dir/coordinator" "$dir/worker"
else
    echo "pki.sh: not root: chown $dir/coordinator and $dir/worker to 65534:65534 yourself" >&2
fi
# The CA key stays only with the coordinator (it signs joining workers).
rm -f "$ca/ca.key"
echo "pki.sh: cluster CA and certificates in $dir (coordinator name $name)" >&2

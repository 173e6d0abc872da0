#!/usr/bin/env bash
# Installs paravol for systemd on this host: the binary to /usr/local/bin,
# the example configs to /etc/paravol/ (never overwriting edited ones) and
# the units to /etc/systemd/system. Running it again changes nothing that is
# already in place.
#
#   deploy/systemd/install.sh [--dry-run] [--root DIR] [--binary PATH]
#                             [--enable worker|coordinator|both]
#
#   --dry-run   print what would be done, change nothing
#   --root DIR  install under DIR instead of / (a staging tree or an image);
#               systemctl is then never called
#   --binary P  the paravol binary (default: target/release/paravol of this
#               checkout; build it with `cargo build --release`)
#   --enable R  also `systemctl enable --now` the worker, the coordinator or
#               both (only with --root /)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"

dry_run=0
root=/
binary="$repo/target/release/paravol"
enable=""

usage() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "${BASH_SOURCE[0]}"; }

while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) dry_run=1 ;;
        --root) root="${2:?--root needs a directory}"; shift ;;
        --binary) binary="${2:?--binary needs a path}"; shift ;;
        --enable) enable="${2:?--enable needs worker, coordinator or both}"; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown argument '$1'" >&2; usage >&2; exit 2 ;;
    esac
    shift
done

case "$enable" in
    ""|worker|coordinator|both) ;;
    *) echo "install.sh: --enable takes worker, coordinator or both" >&2; exit 2 ;;
esac

root="${root%/}"    # "/" becomes "", so "$root/etc" is "/etc".

if [ ! -x "$binary" ]; then
    echo "install.sh: no executable at $binary (run 'cargo build --release' or pass --binary)" >&2
    exit 1
fi

run() {
    if [ "$dry_run" = 1 ]; then
        echo "would run: $*"
    else
        echo "+ $*"
        "$@"
    fi
}

changed=0

# install_file SRC DEST MODE: installs SRC as DEST unless DEST already has the
# same bytes.
install_file() {
    local src="$1" dest="$2" mode="$3"
    if [ -f "$dest" ] && cmp -s "$src" "$dest"; then
        echo "unchanged: $dest"
        return
    fi
    run install -D -m "$mode" "$src" "$dest"
    changed=1
}

# install_config SRC DEST: a config is the operator's once installed; a newer
# example goes next to it as DEST.example instead of replacing it.
install_config() {
    local src="$1" dest="$2"
    if [ ! -e "$dest" ]; then
        run install -D -m 0644 "$src" "$dest"
    elif cmp -s "$src" "$dest"; then
        echo "unchanged: $dest"
    else
        echo "kept (edited): $dest"
        install_file "$src" "$dest.example" 0644
    fi
}

install_dir() {
    local dir="$1" mode="$2"
    if [ -d "$dir" ]; then
        echo "exists: $dir"
    else
        run install -d -m "$mode" "$dir"
    fi
}

install_file "$binary" "$root/usr/local/bin/paravol" 0755
install_dir "$root/etc/paravol" 0755
install_config "$repo/deploy/config/worker.toml" "$root/etc/paravol/worker.toml"
install_config "$repo/deploy/config/coordinator.toml" "$root/etc/paravol/coordinator.toml"
# The data root of the example configs: bricked stores go here, readable by
# the services' dynamic users.
install_dir "$root/srv/paravol/data" 0755
for unit in paravol-worker.service paravol-coordinator.service; do
    install_file "$here/$unit" "$root/etc/systemd/system/$unit" 0644
done

if [ -n "$root" ]; then
    echo "installed under $root; not calling systemctl"
    exit 0
fi

if [ -d /run/systemd/system ]; then
    if [ "$changed" = 1 ]; then
        run systemctl daemon-reload
    fi
    case "$enable" in
        worker) run systemctl enable --now paravol-worker.service ;;
        coordinator) run systemctl enable --now paravol-coordinator.service ;;
        both) run systemctl enable --now paravol-coordinator.service paravol-worker.service ;;
    esac
else
    echo "systemd is not running here: skipped 'systemctl daemon-reload'${enable:+ and enabling}"
fi

if [ -z "$enable" ]; then
    echo "next: edit /etc/paravol/*.toml, then 'systemctl enable --now paravol-coordinator' (one host)"
    echo "      and 'systemctl enable --now paravol-worker' (each render host)"
fi

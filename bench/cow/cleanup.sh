#!/usr/bin/env bash
# cleanup.sh - remove what `paravol bench cow` left behind after it was killed
# with SIGKILL (on exit, errors, Ctrl-C and SIGTERM it removes everything itself,
# and every run sweeps what dead runs left). Root only.
#
#   bench/cow/cleanup.sh          remove the testbeds of runs whose process is gone
#   bench/cow/cleanup.sh --all    remove every paravol-cow-* testbed, running or not
#   bench/cow/cleanup.sh --list   only list what exists
#
# A testbed of run PID is: namespaces paravol-cow-PID-sw and -hI, the root-side
# veth pvcPID, and the cgroup /sys/fs/cgroup/cpu/paravol-cow-PID/{coordinator,wsI}
# holding its daemons.
set -euo pipefail
CG=/sys/fs/cgroup/cpu
mode=${1:-stale}

tags() {
  { ip netns list | awk '{print $1}' | sed -n 's/^\(paravol-cow-[0-9]*\)-.*/\1/p'
    ls -d "$CG"/paravol-cow-* 2>/dev/null | xargs -r -n1 basename
    ip -o link show | sed -n 's/^[0-9]*: pvc\([0-9]*\)[@:].*/paravol-cow-\1/p'
  } | sort -u
}

remove() {  # tag
  local tag=$1 pid=${1#paravol-cow-} d p
  for d in "$CG/$tag"/*/; do
    [ -f "$d/cgroup.procs" ] || continue
    for p in $(cat "$d/cgroup.procs"); do kill -9 "$p" 2>/dev/null || true; done
  done
  sleep 0.3
  for n in $(ip netns list | awk '{print $1}' | grep -E "^$tag-" || true); do ip netns del "$n"; done
  ip link del "pvc$pid" 2>/dev/null || true
  for d in "$CG/$tag"/*/; do [ -d "$d" ] && rmdir "$d" 2>/dev/null || true; done
  rmdir "$CG/$tag" 2>/dev/null || true
  echo "removed $tag"
}

for tag in $(tags); do
  pid=${tag#paravol-cow-}
  case "$mode" in
    --list) if [ -d "/proc/$pid" ]; then echo "$tag (running)"; else echo "$tag (stale)"; fi ;;
    --all) remove "$tag" ;;
    stale) if [ -d "/proc/$pid" ]; then echo "kept $tag (process $pid is running)"; else remove "$tag"; fi ;;
    *) sed -n '2,10p' "$0"; exit 2 ;;
  esac
done

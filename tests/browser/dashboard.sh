#!/usr/bin/env bash
# Browser test of the paravol dashboard, in Debian's headless Chromium.
#
# Usage:
#   tests/browser/dashboard.sh URL [TOKEN]
#     URL     the dashboard, e.g. http://127.0.0.1:8080/ (a running job must be
#             on it: the coordinator of `paravol demo --hold`, or the simulation
#             `cargo run -p paravol-dashboard --example simulated`)
#     TOKEN   the read (and cancel) token, if the coordinator has one; better
#             passed as PARAVOL_TOKEN=... so it stays out of the process list
#   Environment:
#     OUT=DIR          where the screenshot and DOM go (default target/browser)
#     NO_CANCEL=1      do not click Cancel (the job is left running)
#     LOGIN=1          sign in through the login form (cookie) instead of
#                      sending the token as an Authorization header
#     TIMEOUT_S=N      how long each check may wait (default 30)
#
# What it checks, all from the page as a user sees it:
#   1. a job row (#job-<id>) is shown and the status shows the live event stream;
#   2. the traffic heatmap has a cell (#traffic td[data-bytes-per-s]) above 0;
#   3. the progress of a running job (#job-<id> .progress[data-done]) advances;
#   4. clicking #cancel-<id> turns the job cancelled and its progress stops;
#   5. uploading an invalid job file shows the server's error (#submit-result).
# It writes OUT/dashboard.png (screenshot) and OUT/dashboard.html (the DOM).
#
# Chromium is driven through its DevTools protocol rather than with
# --dump-dom/--screenshot alone, because those cannot send the token
# (Authorization header) nor click, and because checking that progress
# advances needs two looks at one live page. Screenshot and DOM dump are
# still taken, through the same protocol.
#
# If chromium is missing it is installed with apt-get; when that is not
# possible the script prints "skipped: <why>" and exits 0. Exit 1: a check
# failed (the reason is printed). Exit 2: bad usage.
set -euo pipefail

if [[ $# -lt 1 || $# -gt 2 || "$1" == -* ]]; then
    sed -n '2,23p' "$0" >&2
    exit 2
fi
url="$1"
token="${2:-${PARAVOL_TOKEN:-}}"
out="${OUT:-target/browser}"

find_chromium() {
    command -v chromium || command -v chromium-browser || true
}

chromium="$(find_chromium)"
if [[ -z "$chromium" ]]; then
    if ! command -v apt-get >/dev/null; then
        echo "skipped: chromium is not installed and apt-get is not available"
        exit 0
    fi
    if [[ "$(id -u)" != 0 ]]; then
        echo "skipped: chromium is not installed and installing it needs root"
        exit 0
    fi
    echo "installing chromium with apt-get" >&2
    export DEBIAN_FRONTEND=noninteractive
    if ! apt-get install -y --no-install-recommends chromium >/tmp/paravol-apt.log 2>&1; then
        apt-get update >>/tmp/paravol-apt.log 2>&1 || true
        if ! apt-get install -y --no-install-recommends chromium >>/tmp/paravol-apt.log 2>&1; then
            echo "skipped: apt-get could not install chromium ($(tail -n 1 /tmp/paravol-apt.log))"
            exit 0
        fi
    fi
    chromium="$(find_chromium)"
    if [[ -z "$chromium" ]]; then
        echo "skipped: apt-get ran but no chromium binary appeared"
        exit 0
    fi
fi
if ! command -v python3 >/dev/null; then
    echo "skipped: python3 (which drives chromium) is not installed"
    exit 0
fi

mkdir -p "$out"
profile="$(mktemp -d)"
log="$(mktemp)"
chromium_pid=""
cleanup() {
    if [[ -n "$chromium_pid" ]]; then
        # Chromium's helper processes outlive the browser for a moment and
        # keep writing to the profile: stop them too, then remove it, and
        # never let the clean-up decide the test's exit status.
        pkill -P "$chromium_pid" 2>/dev/null || true
        kill "$chromium_pid" 2>/dev/null || true
        wait "$chromium_pid" 2>/dev/null || true
    fi
    for _ in 1 2 3 4 5; do
        rm -rf "$profile" "$log" 2>/dev/null && break
        sleep 0.5
    done
    return 0
}
trap cleanup EXIT

"$chromium" --headless --no-sandbox --disable-gpu --disable-dev-shm-usage \
    --no-first-run --no-default-browser-check --disable-extensions \
    --window-size=1400,1100 --remote-debugging-port=0 \
    --user-data-dir="$profile" about:blank >"$log" 2>&1 &
chromium_pid=$!

PARAVOL_URL="$url" PARAVOL_TOKEN="$token" PARAVOL_OUT="$out" \
    PARAVOL_PROFILE="$profile" PARAVOL_CANCEL="$([[ -n "${NO_CANCEL:-}" ]] && echo 0 || echo 1)" \
    PARAVOL_TIMEOUT_S="${TIMEOUT_S:-30}" PARAVOL_LOGIN="${LOGIN:-0}" \
    python3 "$(dirname "$0")/cdp_check.py" || {
    status=$?
    echo "chromium's log ends:" >&2
    grep -v -e dbus -e "^$" "$log" | tail -n 5 >&2 || true
    exit "$status"
}
